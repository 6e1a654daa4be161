"""Converting an audit set to another control mode, with every converted branch re-verified.

Each branch is replayed once from reset(seed) in the target mode, its actions converted step by step from the state
reached (the joint targets the end-effector controller computes there, or the same position delta with zero
rotation), and kept only where its label and start are unchanged. A unit whose positive changes is excluded
(`B_convert_pos`), a changed failing branch too (`B_convert`). The set keeps its splits and unit ids.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import CONVERSION_MODES, TRAJECTORY_ATOL
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import outputs, writing
from worldmodel_audit.dataset.admission import B_CONVERT, B_CONVERT_POS, NO_NEGATIVE, Exclusion
from worldmodel_audit.dataset.compare import slice_deltas, trajectory_delta
from worldmodel_audit.dataset.format import AuditSet, Branch
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.replay import Starts, replay_for

UNCHANGED_KEYS = ("actions", fmt.SOURCE_ACTIONS)  # what a conversion changes; the rest is compared for bitwise


@dataclass(frozen=True)
class Replayed:
    """One branch replayed in the target mode: its arrays, label and start."""

    env_id: str
    episode_id: int
    arrays: dict[str, np.ndarray] = field(repr=False)
    success: bool
    init_state_sha256: str
    goal: list[float]


@dataclass
class Conversion:
    """What a conversion kept and dropped, per family (`positive` and `random_failure` for those roles)."""

    control_mode: str
    replayed: Counter = field(default_factory=Counter)
    label_agree: Counter = field(default_factory=Counter)
    kept: Counter = field(default_factory=Counter)
    bitwise: Counter = field(default_factory=Counter)
    within: Counter = field(default_factory=Counter)  # kept, with a trajectory within TRAJECTORY_ATOL of the source's
    bounds: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def add(self, group: str, label_agrees: bool, kept: bool, bitwise: bool, within: bool = False) -> None:
        self.replayed[group] += 1
        self.label_agree[group] += label_agrees
        self.kept[group] += kept
        self.bitwise[group] += bitwise
        self.within[group] += within

    def fraction(self, counts: Counter, group: str | None = None) -> float:
        """counts / replayed, for one group or over all of them."""
        n = self.replayed[group] if group else sum(self.replayed.values())
        return (counts[group] if group else sum(counts.values())) / n if n else 1.0

    def record(self, source: AuditSet) -> dict[str, Any]:
        """The manifest's `conversion` entry (content only: no machine paths, they would change the hash)."""
        groups = sorted(self.replayed)
        return {"control_mode": self.control_mode,
                "source": {"content_hash": source.content_hash,
                           "control_modes": {t: source.control_mode_of(t) for t in source.env_ids}},
                "branches": {"replayed": sum(self.replayed.values()), "kept": sum(self.kept.values()),
                             "label_agreement": self.fraction(self.label_agree),
                             "bitwise": sum(self.bitwise.values()), "within_tolerance": sum(self.within.values()),
                             "trajectory_atol": TRAJECTORY_ATOL},
                "per_family": {g: {"replayed": self.replayed[g], "kept": self.kept[g],
                                   "label_agreement": self.fraction(self.label_agree, g),
                                   "bitwise": self.bitwise[g], "within_tolerance": self.within[g]} for g in groups},
                "action_bounds": self.bounds}


def group_of(branch: Branch) -> str:
    """The row a branch is counted under: its family, or its role for positives and random failures."""
    return branch.family or branch.role


def _replay_chunk(item: tuple[str, Starts, str, list[tuple[int, int, np.ndarray]]]
                  ) -> tuple[list[Replayed], dict, list]:
    """Replay one chunk of (episode_id, seed, actions) of a task, from the source's recorded starts, converted to
    `mode`; with the mode's bounds and the task's observation layout."""
    env_id, source, mode, rows = item
    replay = replay_for(source, control_mode=mode)
    out = []
    for episode_id, seed, actions in rows:
        r = replay(env_id, seed, actions)
        out.append(Replayed(env_id, episode_id, fmt.rollout_arrays(r), r.succeeded, r.init_state_sha256,
                            [float(x) for x in r.goal]))
    sim = replay.simulator(env_id)
    low, high = sim.action_bounds()
    return out, {"low": low.tolist(), "high": high.tolist()}, sim.observation_layout()


def _state_digest(arrays: dict[str, np.ndarray]) -> str:
    return fmt.data_sha256({k: v for k, v in arrays.items() if k not in UNCHANGED_KEYS})


def check_convertible(aset: AuditSet, control_mode: str) -> None:
    """A set in the tasks' own control mode, on CPU physics, and a target mode we convert to."""
    if control_mode not in CONVERSION_MODES:
        raise AuditError(f"unknown control mode {control_mode!r}; convert to one of {', '.join(CONVERSION_MODES)}")
    if aset.control_mode is not None:
        raise AuditError(f"{aset.label} is already converted (to {aset.control_mode}); convert its source set "
                         f"(content hash {aset.manifest['conversion']['source']['content_hash'][:16]})")
    if aset.sim_backend != "cpu":
        raise AuditError(f"{aset.label} was labelled on {aset.sim_backend} physics; conversion replays on the CPU "
                         "backend only")


def replay_converted(aset: AuditSet, control_mode: str, workers: int = 1, executor: str = "local",
                     address: str | None = None, progress: bool | None = None) -> tuple[dict, dict, dict]:
    """Every branch replayed in `control_mode`: {(env_id, episode_id): Replayed}, each task's action bounds and its
    observation layout."""
    items = [(b.env_id, aset.starts([(b.env_id, b.seed)]), control_mode, [(b.episode_id, b.seed, b.actions)])
             for b in aset.branches]
    replayed, bounds, layouts = {}, {}, {}
    bar = progress_bar(total=len(items), desc=f"convert {control_mode}", unit="branch", enabled=progress)
    with make_executor(executor, workers, address) as ex, bar:
        for rows, task_bounds, layout in ex.map(_replay_chunk, items):
            for r in rows:
                replayed[(r.env_id, r.episode_id)] = r
                bounds.setdefault(r.env_id, task_bounds)
                layouts.setdefault(r.env_id, layout)
                bar.update()
    return replayed, bounds, layouts


def _kept(branch: Branch, r: Replayed) -> bool:
    """The replay ends as the branch's label says and starts where the source branch started."""
    same_goal = np.array_equal(np.asarray(r.goal, np.float32), branch.goal)
    return r.init_state_sha256 == branch.init_state_sha256 and same_goal and r.success == branch.success


def decide(aset: AuditSet, replayed: dict, control_mode: str,
           layouts: dict | None = None) -> tuple[Conversion, list[Branch], list[Exclusion]]:
    """Which branches the converted set keeps (in the source's order) and why the others are excluded: a branch
    whose replay changed, and every paired branch of a unit whose positive changed or that has no failure left.
    The trajectory comparisons with the source (bitwise, within the tolerance) are counted, never decisive."""
    held, excluded = {}, []
    for b in aset.branches:
        held[(b.env_id, b.episode_id)] = _kept(b, replayed[(b.env_id, b.episode_id)])
        if not held[(b.env_id, b.episode_id)]:
            reason = B_CONVERT_POS if b.role == "positive" else B_CONVERT
            excluded.append(Exclusion(b.env_id, b.seed, reason, b.operator, b.params if b.role != "positive" else None))
    positives = {b.unit_id for b in aset.branches if b.role == "positive" and held[(b.env_id, b.episode_id)]}
    failing = {b.unit_id for b in aset.branches if b.role == "negative" and held[(b.env_id, b.episode_id)]}
    excluded += [Exclusion(b.env_id, b.seed, NO_NEGATIVE) for b in aset.branches
                 if b.role == "positive" and b.unit_id in positives - failing]
    units = positives & failing
    kept = [b for b in aset.branches if held[(b.env_id, b.episode_id)]
            and (b.role == "random_failure" or b.unit_id in units)]
    conv, written = Conversion(control_mode), {(b.env_id, b.episode_id) for b in kept}
    for b in aset.branches:
        r, key = replayed[(b.env_id, b.episode_id)], (b.env_id, b.episode_id)
        drift = trajectory_delta(slice_deltas(b.obs, r.arrays["obs"], (layouts or {}).get(b.env_id, [])))
        conv.add(group_of(b), r.success == b.success, key in written,
                 key in written and _state_digest(r.arrays) == _state_digest(b.arrays),
                 key in written and drift <= TRAJECTORY_ATOL)
    return conv, kept, excluded


def _task_doc(aset: AuditSet, env_id: str, control_mode: str) -> dict[str, Any]:
    doc = json.loads((aset.path / aset.manifest["files"][env_id]["json"]).read_text())
    doc.pop("episodes", None)
    doc["env_info"]["env_kwargs"] = {**doc["env_info"]["env_kwargs"], "control_mode": control_mode}
    return doc


def write_converted(aset: AuditSet, kept: list[Branch], replayed: dict, conv: Conversion,
                    excluded: list[Exclusion], out: str | os.PathLike) -> Path:
    """Write the kept branches, renumbered per task, in `conv.control_mode` (ManiSkill's trajectory layout)."""
    tasks = {}
    for env_id in aset.env_ids:
        items = []
        for b in (b for b in kept if b.env_id == env_id):
            meta = {**b.meta, "episode_id": len(items), "control_mode": conv.control_mode,
                    "source_episode_id": b.episode_id}
            items.append((meta, replayed[(env_id, b.episode_id)].arrays))
        if items:  # a task none of whose branches held in the mode gets no file; its exclusions say why
            tasks[env_id] = (_task_doc(aset, env_id, conv.control_mode), items)
    if not tasks:
        reasons = sorted({x.reason for x in excluded})
        raise AuditError(f"no branch of {aset.label} kept its label and start in {conv.control_mode}, so nothing "
                         f"is written; {len(excluded)} exclusion(s): {'; '.join(reasons[:3])}")
    manifest = {k: v for k, v in aset.manifest.items() if k not in ("files", "content_hash", "schema")}
    metas = [m for _, items in tasks.values() for m, _ in items]
    manifest.update(summarize(metas, [*aset.manifest.get("excluded", []), *(x.to_json() for x in excluded)]))
    manifest["conversion"] = conv.record(aset)
    return writing.write(out, manifest, tasks, observations_from=aset.path)  # the same starts: their images too


def convert(aset: AuditSet, control_mode: str, out: str | os.PathLike, workers: int = 1, executor: str = "local",
            address: str | None = None, progress: bool | None = None) -> tuple[Path, Conversion]:
    """Convert `aset` to `control_mode`, replaying every branch there, and write the kept ones to `out`."""
    check_convertible(aset, control_mode)
    with outputs.writing(out):  # one writer of `out`, from the check to the swap
        outputs.require_replaceable(Path(out))
        if Path(out).resolve() == aset.path.resolve():
            raise AuditError(f"refusing to write the converted set over its source {aset.label}; pick another --out")
        replayed, bounds, layouts = replay_converted(aset, control_mode, workers, executor, address, progress)
        conv, kept, excluded = decide(aset, replayed, control_mode, layouts)
        conv.bounds = {env_id: bounds[env_id] for env_id in aset.env_ids if env_id in bounds}
        return write_converted(aset, kept, replayed, conv, excluded, out), conv
