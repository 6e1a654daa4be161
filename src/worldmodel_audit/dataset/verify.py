"""Re-verify an audit set on this machine: every branch replayed from its recorded start, and everything that must
agree on every machine checked (`dataset.compare`): the start against reset(seed) within `START_ATOL`, obs0
against the observation of that start, the goal against the env's, the label exactly, each unit's split against
the split rule, the camera images (if any) against a fresh render, and (with fragility draws) that no label flips
when the start moves by a few ulps. Trajectories are compared too, and reported: bitwise, within
`TRAJECTORY_ATOL`, and the largest |Δ| per observation slice. Where the manifest records its build plan, the set
must be complete: every planned base and branch present or excluded, each exclusion re-derived by replay
(`dataset.completeness`).
"""

from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

from worldmodel_audit.core.defaults import FRAGILITY_DRAWS, START_ATOL, TRAJECTORY_ATOL
from worldmodel_audit.core.keywords import renamed
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.add_observations import image_problems, starts
from worldmodel_audit.dataset.admission import B_CONVERT_POS, assign_splits
from worldmodel_audit.dataset.compare import Agreement, agreement, is_velocity, worst
from worldmodel_audit.dataset.completeness import build_plan, plan_problems, rederive
from worldmodel_audit.dataset.format import AuditSet, Branch
from worldmodel_audit.dataset.fragility import Probe, fragile
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import batch_size
from worldmodel_audit.sim.replay import Starts, replay_for
from worldmodel_audit.sim.start import DIFFERS, EXACT, RESTORED

BUILT_SPLITS = ("train", "val", "test")  # the splits the split rule assigns; `found` and `mined` derive from them


@dataclass
class Verification:
    """What a fresh replay of every branch says about the stored set on this machine."""

    total: int = 0
    label_agree: int = 0
    bitwise: int = 0
    within_tolerance: int = 0
    starts: Counter = field(default_factory=Counter)  # per branch: exact / restored / differs
    max_start_delta: float = 0.0
    slices: dict[str, dict[str, float]] = field(default_factory=dict)  # env_id -> slice -> max |Δobs|
    problems: list[dict[str, Any]] = field(default_factory=list)  # what must agree and does not
    fragile: list[dict[str, Any]] = field(default_factory=list)
    fragility_draws: int = 0
    drifted: list[dict[str, Any]] = field(default_factory=list)  # trajectories beyond the tolerance (reported)
    split_rule: str = "checked"  # or "not recorded" (no split fractions to check against), or "mined" (a mined set)
    images: int = 0  # starts whose stored camera images were compared with a fresh render
    completeness: str = "checked"  # or "not recorded": the manifest records no build plan to check against
    exclusions_replayed: int = 0  # exclusions standing in for planned bases and branches, re-derived by replay

    @property
    def label_agreement(self) -> float:
        return self.label_agree / self.total if self.total else 1.0

    @property
    def data_agreement(self) -> float:
        """The fraction of trajectories bitwise equal to the stored ones (one machine's floating point)."""
        return self.bitwise / self.total if self.total else 1.0

    @property
    def ok(self) -> bool:
        """Every check that must hold on every machine holds, and no label is fragile."""
        return not self.problems and not self.fragile

    def add(self, branch: Branch, agrees: Agreement, is_fragile: bool) -> None:
        """Count one replayed branch against its stored self."""
        self.total += 1
        self.label_agree += agrees.label
        self.bitwise += agrees.bitwise
        self.within_tolerance += agrees.within_tolerance
        self.starts[agrees.start] += 1
        self.max_start_delta = max(self.max_start_delta, agrees.start_delta or 0.0)
        task = self.slices.setdefault(branch.env_id, {})
        task.update(worst([task, agrees.slices]))
        where = _where(branch)
        self.problems += [{**where, "check": p.split(":", 1)[0], "detail": p} for p in agrees.problems()]
        if is_fragile:
            self.fragile.append(where)
        if not agrees.within_tolerance:
            self.drifted.append({**where, "max_delta": agrees.trajectory_delta})

    def to_json(self) -> dict[str, Any]:
        return {"branches": self.total, "ok": self.ok, "label_agreement": self.label_agreement,
                "label_disagreements": self.total - self.label_agree, "bitwise": self.bitwise,
                "data_agreement": self.data_agreement, "within_tolerance": self.within_tolerance,
                "trajectory_atol": TRAJECTORY_ATOL, "start_atol": START_ATOL, "starts": dict(self.starts),
                "max_start_delta": self.max_start_delta, "max_delta_per_slice": self.slices,
                "fragility_draws": self.fragility_draws, "fragile": self.fragile, "split_rule": self.split_rule,
                "images_checked": self.images, "completeness": self.completeness,
                "exclusions_replayed": self.exclusions_replayed,
                "problems": self.problems,
                "drifted": self.drifted}


def _where(branch: Branch) -> dict[str, Any]:
    return {"env_id": branch.env_id, "episode_id": branch.episode_id, "unit_id": branch.unit_id,
            "role": branch.role, "operator": branch.operator, "split": branch.split}


Row = tuple[int, int, Any, Any, bool, str, Any, Any]  # episode id, seed, actions, source, label, role, op, λ


def _replay_chunk(item: tuple[str, Starts, int, list[Row], int]) -> tuple[str, list[tuple[int, Any, str, bool]], list]:
    """Replay one batch of branches of one task from their recorded starts, and each from `draws` perturbed
    starts; the task, (episode id, rollout, data hash as stored, fragile) per branch, and its observation layout."""
    env_id, source, num_envs, rows, draws = item
    replay = replay_for(source, num_envs=num_envs)
    rollouts = replay.many(env_id, [r[1] for r in rows], [r[2] for r in rows])
    sim = replay.simulator(env_id)
    probes = [Probe(seed, actions, source.recorded_start(env_id, seed), label, role, op, params)
              for _, seed, actions, _, label, role, op, params in rows]
    checkable = all(r.start != DIFFERS for r in rollouts) and all(p.start is not None for p in probes)
    flags = fragile(sim, probes, draws) if checkable else [False] * len(rows)
    out = [(row[0], r, fmt.data_sha256(fmt.rollout_arrays(replace(r, source_actions=row[3]))), flag)
           for row, r, flag in zip(rows, rollouts, flags, strict=True)]
    return env_id, out, sim.observation_layout()


@renamed(aset="audit_set")
def verify(audit_set: AuditSet, workers: int = 1, progress: bool | None = None, executor: str = "local",
           address: str | None = None, num_envs: int | None = None,
           fragility_draws: int = FRAGILITY_DRAWS) -> Verification:
    """Replay all branches on the physics backend the set's labels came from, in its control mode, from their
    recorded starts, and check them (a set is never verified on another backend than its own)."""
    aset = audit_set
    size = batch_size(aset.sim_backend, num_envs)
    result = Verification(fragility_draws=fragility_draws, split_rule=split_rule(aset))
    result.problems += split_problems(aset) + start_problems(aset) + completeness_problems(aset, result)
    by_key = {(b.env_id, b.episode_id): b for b in aset.branches}
    items = []
    for env_id in aset.env_ids:
        branches = [b for b in aset.branches if b.env_id == env_id]
        source = aset.starts({(env_id, b.seed) for b in branches})
        rows = [(b.episode_id, b.seed, b.actions, b.arrays.get(fmt.SOURCE_ACTIONS) if aset.control_mode else None,
                 b.success, b.role, b.operator, b.params) for b in branches]
        items += [(env_id, source, size, rows[lo:lo + size], fragility_draws) for lo in range(0, len(rows), size)]
    bar = progress_bar(total=len(by_key), desc="verify", unit="branch", enabled=progress)
    with make_executor(executor, workers, address) as ex, bar:
        for env_id, chunk, layout in ex.map(_replay_chunk, items):
            for episode_id, rollout, digest, flag in chunk:
                branch = by_key[(env_id, episode_id)]
                result.add(branch, agreement(branch, rollout, digest, layout), flag)
                bar.update()
    if aset.observations is not None:
        result.problems += image_problems(aset, workers, executor, address, progress)
        result.images = sum(len(seeds) for seeds in starts(aset).values())
    return result


def completeness_problems(aset: AuditSet, result: Verification) -> list[dict[str, Any]]:
    """What the build plan needs and the set lacks, and every exclusion standing in for it that a replay does not
    bear out (recorded in `result`: whether a plan was checked, how many exclusions were replayed)."""
    plan = build_plan(aset)
    if plan is None:
        result.completeness = "not recorded"
        return []
    problems, claims = plan_problems(aset)
    result.exclusions_replayed = len(claims) if aset.control_mode is None else 0
    return problems + rederive(aset, claims, int(plan.get("fragility_draws", FRAGILITY_DRAWS)))


def is_mined_set(aset: AuditSet) -> bool:
    """A set `wmaudit mine` wrote (its manifest records the mining run): every unit is of split `mined`, from a
    fresh seed, so no train/val/test unit stands behind it."""
    return isinstance(aset.manifest.get("mining"), dict)


def split_rule(aset: AuditSet) -> str:
    """How `verify` checks the set's splits: against the recorded split rule, as a mined set's, or not at all."""
    return "mined" if is_mined_set(aset) else "checked" if split_fractions(aset) else "not recorded"


def split_problems(aset: AuditSet) -> list[dict[str, Any]]:
    """Units whose split is not the one the split rule gives (a salted permutation of each task's bases, cut by
    the build's fractions), and derived units (`found`, `mined`) without a base of their seed; in a mined set,
    units of any split but `mined`."""
    if is_mined_set(aset):
        return [{"unit_id": u.unit_id, "env_id": u.env_id, "check": "split",
                 "detail": f"split: a {u.split} unit in a mined set (its units are all of split mined)"}
                for u in aset.units.values() if u.split != fmt.MINED_SPLIT]
    fractions = split_fractions(aset)
    units = list(aset.units.values())
    built = {(u.env_id, u.seed): u for u in units if u.split in BUILT_SPLITS}
    out = []
    for u in units:
        if u.split not in BUILT_SPLITS and (u.env_id, u.seed) not in built:
            out.append({"unit_id": u.unit_id, "env_id": u.env_id, "check": "split",
                        "detail": f"split: a {u.split} unit whose seed {u.seed} has no train/val/test unit"})
        elif u.split == fmt.MINED_SPLIT and built[(u.env_id, u.seed)].split != "train":
            out.append({"unit_id": u.unit_id, "env_id": u.env_id, "check": "split",
                        "detail": f"split: mined from a {built[(u.env_id, u.seed)].split} unit, not a train unit"})
    if not fractions:
        return out
    dropped = {(e["env_id"], int(e["seed"])) for e in aset.manifest.get("excluded", [])
               if e.get("reason") == B_CONVERT_POS}  # a conversion drops bases after the splits were drawn
    for env_id in aset.env_ids:
        seeds = sorted({s for (t, s) in built if t == env_id} | {s for (t, s) in dropped if t == env_id})
        rule = assign_splits(seeds, fractions, zlib.crc32(env_id.encode()))
        out += [{"unit_id": u.unit_id, "env_id": env_id, "check": "split",
                 "detail": f"split: stored {u.split}, the split rule gives {rule[u.seed]}"}
                for (t, s), u in sorted(built.items()) if t == env_id and rule.get(s) != u.split]
    return out


def split_fractions(aset: AuditSet) -> list[float] | None:
    """The (train, val, test) fractions the set's build drew its splits with, where it records them."""
    return aset.manifest.get("build", {}).get("split_fractions")


def start_problems(aset: AuditSet) -> list[dict[str, Any]]:
    """Branches whose recorded start, state hash or goal is not their seed's (every branch of a seed shares one)."""
    out = []
    for b in aset.branches:
        start = aset.recorded_start(b.env_id, b.seed)
        own = b.recorded_start()
        if start is None:
            if b.role != "random_failure":
                out.append({**_where(b), "check": "start", "detail": "start: no positive of this seed"})
            continue
        if own is None or b.init_state_sha256 != start.init_state_sha256 or \
                not (b.goal.shape == start.goal.shape and (b.goal == start.goal).all()) or \
                any(not (own.state.get(k) is not None and (own.state[k] == v).all()) for k, v in start.state.items()):
            out.append({**_where(b), "check": "start",
                        "detail": "start: its recorded start, state hash or goal differs from its seed's positive"})
    return out


def summary_lines(result: Verification) -> list[str]:
    """The verification in a few lines: what must agree, then how far the trajectories drifted."""
    s = result.starts
    lines = [f"labels agree {result.label_agree}/{result.total} ({result.label_agreement:.1%}); starts: "
             f"{s[EXACT]} exact, {s[RESTORED]} restored from a reset within {START_ATOL:g} (max "
             f"{result.max_start_delta:.2g}), {s[DIFFERS]} beyond it",
             f"trajectories: {result.bitwise} bitwise equal, {result.within_tolerance} within {TRAJECTORY_ATOL:g} "
             "(non-velocity observations; contact is chaotic, labels are what must agree)"]
    for env_id, slices in result.slices.items():
        parts = ", ".join(f"{k} {v:.2g}{' (vel)' if is_velocity(k) else ''}" for k, v in slices.items())
        lines.append(f"  {env_id} max |Δ| per slice: {parts}")
    if result.images:
        lines.append(f"camera images: {result.images} starts re-rendered and compared with the stored images")
    if result.split_rule == "mined":
        lines.append("splits: a mined set, every unit of split mined (fresh seeds: no split rule to check)")
    elif result.split_rule != "checked":
        lines.append("split rule: not checked (the manifest records no split fractions)")
    if result.completeness != "checked":
        lines.append("completeness: not checked (the manifest records no build plan)")
    else:
        lines.append(f"completeness: every base and branch of the build plan present or excluded; "
                     f"{result.exclusions_replayed} exclusion(s) re-derived by replay")
    if result.fragility_draws:
        lines.append(f"fragile labels: {len(result.fragile)} (each branch replayed from {result.fragility_draws} "
                     "starts moved by a few ulps)")
    else:
        lines.append("fragile labels: not checked (--fragility-draws 0)")
    lines += [f"  FRAGILE: {f['unit_id']} {f['role']} {f['operator'] or ''}".rstrip() for f in result.fragile[:20]]
    lines += [f"  PROBLEM: {p['unit_id']} {p.get('role', '')} {p.get('operator') or ''}: {p['detail']}"
              for p in result.problems[:20]]
    return lines
