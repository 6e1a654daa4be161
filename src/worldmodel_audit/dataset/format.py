"""The audit set on disk: a manifest plus, per task, a ManiSkill trajectory pair `<EnvId>.h5` + `<EnvId>.json`.

The layout is `RecordEpisode`'s (`traj_<i>/actions, obs, env_states, success, terminated, truncated`), so
`python -m mani_skill.trajectory.replay_trajectory --traj-path <set>/<EnvId>.h5 -b physx_cpu` replays it.
Each episode entry also carries the audit fields (unit_id, role, operator, family, params, split, ...).
Loading validates the schema, every trajectory's data hash and the set's content hash.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from worldmodel_audit.core.defaults import cache_dir
from worldmodel_audit.core.errors import AuditError, AuditSetError
from worldmodel_audit.core.validation import check_document, did_you_mean
from worldmodel_audit.dataset import hdf5, observations, outputs, schema, stamps
from worldmodel_audit.dataset.paths import MANIFEST, REFERENCE_CONTENT_HASH, REFERENCE_NAME, REFERENCE_SET
from worldmodel_audit.dataset.reading import check_episodes, read_episodes, read_json, require
from worldmodel_audit.sim.replay import Starts
from worldmodel_audit.sim.rollout import Rollout
from worldmodel_audit.sim.start import RecordedStart
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.control import action_names

# Schema of the on-disk audit set; bump when the layout or the hashed fields change.
AUDIT_SET_SCHEMA = 1
ROLES = ("positive", "negative", "random_failure")
# `found`: units merged from a search corpus; `mined`: planner picks on train units, replayed (training data only)
SPLITS = ("train", "val", "test", "found", "mined")
OPTIONAL_SPLITS = ("found", "mined")  # listed in a summary only where present
MINED_SPLIT = "mined"
# episode fields a branch shares with its unit's positive (how its env was reset and driven)
EPISODE_TEMPLATE = ("episode_seed", "control_mode", "elapsed_steps", "reset_kwargs")


def episode_template(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The `EPISODE_TEMPLATE` fields of an episode's meta, for a new branch of the same unit."""
    return {k: meta[k] for k in EPISODE_TEMPLATE if k in meta}
# A converted branch's plan in the task's own control mode (what operators edit), beside the converted `actions`.
SOURCE_ACTIONS = "source_actions"
# Manifest keys that are not part of the content hash (they do not change the data or its labels). The start images
# (`observations`) carry their own hashes and are re-rendered from the seeds, so adding them keeps the set's hash.
UNHASHED_MANIFEST_KEYS = ("content_hash", "versions", "created", "build_host", observations.MANIFEST_KEY)


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no whitespace) for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def rollout_arrays(rollout: Rollout) -> dict[str, np.ndarray]:
    """Flatten a rollout into the trajectory group's datasets (slash-separated keys)."""
    arrays = {"actions": rollout.actions, "obs": rollout.obs, "success": rollout.success,
              "terminated": rollout.terminated, "truncated": rollout.truncated}
    arrays.update({f"env_states/{k}": v for k, v in rollout.env_states.items()})
    arrays.update({f"predicates/{k}": v for k, v in rollout.predicates.items()})
    if rollout.source_actions is not None:
        arrays[SOURCE_ACTIONS] = rollout.source_actions
    return arrays


def data_sha256(arrays: Mapping[str, np.ndarray]) -> str:
    """Hash of a trajectory's arrays: names, dtypes, shapes and bytes, in sorted name order."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(canonical_json([key, a.dtype.str, list(a.shape)]))
        h.update(a.tobytes())
    return h.hexdigest()


def content_hash(manifest: Mapping[str, Any], episodes: Mapping[str, list[dict]]) -> str:
    """Hash over the data and metadata: hashed manifest fields plus every episode entry (with its data hash)."""
    hashed = {k: v for k, v in manifest.items() if k not in UNHASHED_MANIFEST_KEYS}
    return hashlib.sha256(canonical_json({"manifest": hashed, "episodes": episodes})).hexdigest()


CORE_ARRAYS = ("actions", "obs")  # what scoring needs; the rest is read on first use unless verified at load


@dataclass(frozen=True)
class Branch:
    """One recorded branch of a contrast unit (or a random failure) with its arrays."""

    env_id: str
    meta: Mapping[str, Any]
    loaded: dict[str, np.ndarray] = field(repr=False)
    source: tuple[Path, str] | None = field(default=None, repr=False)  # (h5 file, group) for lazy reads
    observations: observations.Observations | None = field(default=None, repr=False, compare=False)

    @property
    def arrays(self) -> Mapping[str, np.ndarray]:
        """Every dataset of the trajectory group (read from the file on first use)."""
        if self.source is not None and not self.loaded.get("__complete__"):
            path, key = self.source
            try:
                with h5py.File(path, "r") as f:
                    self.loaded.update(hdf5.read_group(hdf5.member(f, key, str(path)), f"{path}: {key}"))
            except (OSError, KeyError) as exc:
                raise AuditSetError(f"{path}: cannot read {key} ({exc})") from exc
            self.loaded["__complete__"] = np.ones(1, bool)
        return {k: v for k, v in self.loaded.items() if k != "__complete__"}

    @property
    def episode_id(self) -> int:
        return int(self.meta["episode_id"])

    @property
    def unit_id(self) -> str:
        return str(self.meta["unit_id"])

    @property
    def role(self) -> str:
        return str(self.meta["role"])

    @property
    def operator(self) -> str | None:
        return self.meta["operator"]

    @property
    def family(self) -> str | None:
        return self.meta["family"]

    @property
    def params(self) -> dict[str, int]:
        return dict(self.meta["params"])

    @property
    def split(self) -> str:
        return str(self.meta["split"])

    @property
    def seed(self) -> int:
        return int(self.meta["episode_seed"])

    @property
    def success(self) -> bool:
        return bool(self.meta["success"])

    @property
    def goal(self) -> np.ndarray:
        return np.asarray(self.meta["goal"], dtype=np.float32)

    @property
    def init_state_sha256(self) -> str:
        """Hash of the flat env state after reset(seed): every branch of a unit shares it."""
        return str(self.meta["init_state_sha256"])

    @property
    def phases(self) -> list[dict[str, Any]] | None:
        """The expert's phase boundaries (positives only; None on negatives and random failures)."""
        phases = self.meta.get("phases")
        return list(phases) if phases else None

    def recorded_start(self) -> RecordedStart | None:
        """The env state this branch's episode started from (its first env-state row), hash and goal; None for a
        stand-in branch that holds no env states."""
        state = {k.split("/", 1)[1]: v[0] for k, v in self.arrays.items() if k.startswith("env_states/")}
        return RecordedStart(self.seed, state, self.init_state_sha256, self.goal) if state else None

    @property
    def data_sha256(self) -> str:
        """Hash of the branch's arrays as stored: what `verify` and loading compare."""
        return str(self.meta["data_sha256"])

    @property
    def actions(self) -> np.ndarray:
        return self.loaded["actions"]

    @property
    def obs(self) -> np.ndarray:
        return self.loaded["obs"]

    @property
    def predicates(self) -> dict[str, np.ndarray]:
        return {k.split("/", 1)[1]: v for k, v in self.arrays.items() if k.startswith("predicates/")}

    @property
    def plan_actions(self) -> np.ndarray:
        """The actions in the task's own control mode, what operators edit: the source plan of a converted branch."""
        return self.loaded.get(SOURCE_ACTIONS, self.actions)  # loaded with the core arrays when the file has it

    def start_images(self, kinds: Sequence[str]) -> dict[str, np.ndarray]:
        """The camera images of this branch's start by kind (`rgb`, `depth`), read from the set on first use."""
        if self.observations is None:
            raise AuditSetError(f"the set of {self.unit_id} has no camera observations; add them: "
                                f"{observations.add_hint('SET', 'rgb')}")
        return self.observations.read(self.env_id, self.seed, kinds)


@dataclass(frozen=True)
class ContrastUnit:
    """Task, seed, initial state and goal fixed; one verified positive and its verified-failing branches."""

    unit_id: str
    env_id: str
    seed: int
    split: str
    positive: Branch
    negatives: tuple[Branch, ...]

    @property
    def families(self) -> set[str]:
        return {b.family for b in self.negatives if b.family}

    def __repr__(self) -> str:
        return f"ContrastUnit({self.unit_id!r}, split={self.split!r}, negatives={len(self.negatives)})"

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:
        """How Hypothesis prints a drawn unit (its pretty printer would otherwise expand every branch)."""
        printer.text(repr(self))


class AuditSet:
    """A loaded, validated audit set."""

    def __init__(self, path: Path, manifest: dict[str, Any], branches: list[Branch], verified: bool = False,
                 tasks: Iterable[str] | None = None, images: observations.Observations | None = None):
        self.path = path
        self.observations = images  # the start images, read on first use (None: the set has none)
        self._tasks = list(manifest["files"]) if tasks is None else [t for t in manifest["files"] if t in set(tasks)]
        self.verified = verified  # every trajectory matched its data hash (now, or per an unchanged stamp)
        self.manifest = manifest
        self.branches = branches
        self.units = _group_units(branches)
        self.random_failures = [b for b in branches if b.role == "random_failure"]
        self._starts: dict[tuple[str, int], RecordedStart | None] = {}

    @property
    def content_hash(self) -> str:
        return str(self.manifest["content_hash"])

    @property
    def label(self) -> str:
        """How records name this set: `reference` for the shipped one, else its path relative to the working dir."""
        return set_label(self.path)

    @property
    def env_ids(self) -> list[str]:
        """The tasks of this set (or of this view of it, see `only`)."""
        return list(self._tasks)

    @property
    def left_out(self) -> list[str]:
        """Tasks of the set on disk that this view leaves out."""
        return [t for t in self.manifest["files"] if t not in self._tasks]

    def check_tasks(self, tasks: Iterable[str]) -> list[str]:
        """`tasks`, each one of the set's; an unknown one is an AuditError naming it, the closest and the set's."""
        tasks, held = list(tasks), list(self.manifest["files"])
        unknown = [t for t in tasks if t not in held]
        if unknown:
            raise AuditError(f"{self.label} has no task {', '.join(unknown)}{did_you_mean(unknown[0], held)}; "
                             f"it has {', '.join(held)}")
        return tasks

    def only(self, tasks: Iterable[str]) -> AuditSet:
        """A view of the set with only `tasks` (in the set's order); content hash and path are the set's."""
        tasks = set(self.check_tasks(tasks))
        return AuditSet(self.path, self.manifest, [b for b in self.branches if b.env_id in tasks], self.verified,
                        tasks, self.observations)

    @property
    def sim_backend(self) -> str:
        """The physics backend the labels came from (`cpu` or `gpu`); replays of this set use the same one."""
        return str(self.manifest.get("build", {}).get("sim_backend", "cpu"))

    @property
    def control_mode(self) -> str | None:
        """The control mode a conversion put every task's actions in (`wmaudit convert`); None: each task's own."""
        conversion = self.manifest.get("conversion")
        return str(conversion["control_mode"]) if conversion else None

    def control_mode_of(self, env_id: str) -> str:
        """The control mode of a task's actions in this set (as its episodes record it, else the task's own)."""
        if self.control_mode:
            return self.control_mode
        recorded = next((b.meta.get("control_mode") for b in self.branches if b.env_id == env_id), None)
        return str(recorded) if recorded else get_task(env_id).control_mode

    def recorded_start(self, env_id: str, seed: int) -> RecordedStart | None:
        """Where the set's episodes of (task, seed) start, from the first positive of that seed (every branch of a
        seed shares its start; `verify` checks it); None when the set has no such unit."""
        key = (env_id, int(seed))
        if key not in self._starts:
            base = next((b for b in self.branches if b.role == "positive" and (b.env_id, b.seed) == key), None)
            self._starts[key] = None if base is None else base.recorded_start()
        return self._starts[key]

    def starts(self, seeds: Iterable[tuple[str, int]] | None = None) -> Starts:
        """The set as plain replay values (physics, control mode and the recorded starts of the (task, seed) pairs
        `seeds`, default every unit's): what an executor ships to a worker instead of the set."""
        keys = [(u.env_id, u.seed) for u in self.units.values()] if seeds is None else seeds
        found = {(env_id, int(seed)): self.recorded_start(env_id, seed) for env_id, seed in keys}
        return Starts(self.sim_backend, self.control_mode, {k: v for k, v in found.items() if v is not None})

    def action_names(self, env_id: str) -> tuple[str, ...]:
        """What each dimension of a task's actions in this set means (`dx`, ..., `q1`, ..., `gripper`)."""
        width = next((b.actions.shape[-1] for b in self.branches if b.env_id == env_id), 0)
        return action_names(get_task(env_id), self.control_mode, width)

    def action_bounds(self, env_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(low, high) of a task's actions as a converted set records them; None: [-1, 1], the tasks' own mode."""
        bounds = self.manifest.get("conversion", {}).get("action_bounds", {}).get(env_id)
        return None if bounds is None else (np.asarray(bounds["low"], np.float32),
                                            np.asarray(bounds["high"], np.float32))

    def select(self, split: str | None = None, task: str | None = None,
               family: str | None = None) -> list[ContrastUnit]:
        """Units filtered by split, task (env id) and negative family."""
        return [u for u in self.units.values()
                if (split is None or u.split == split) and (task is None or u.env_id == task)
                and (family is None or family in u.families)]

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True) -> AuditSet:
        """Load and validate; raises AuditSetError naming the file and what is wrong."""
        return load(path, verify=verify)


def unit_starts(units: Iterable[ContrastUnit], sim_backend: str = "cpu", control_mode: str | None = None) -> Starts:
    """A replay source for `units` alone: each unit's seed starts where its positive recorded it."""
    found = {(u.env_id, u.seed): u.positive.recorded_start() for u in units}
    return Starts(sim_backend, control_mode, {k: v for k, v in found.items() if v is not None})


def _group_units(branches: Iterable[Branch]) -> dict[str, ContrastUnit]:
    positives = {b.unit_id: b for b in branches if b.role == "positive"}
    negatives: dict[str, list[Branch]] = {}
    for b in branches:
        if b.role == "negative":
            negatives.setdefault(b.unit_id, []).append(b)
    return {uid: ContrastUnit(uid, p.env_id, p.seed, p.split, p, tuple(negatives.get(uid, ())))
            for uid, p in positives.items()}


# ---- loading -----------------------------------------------------------------------------------


def _load_task(root: Path, env_id: str, entry: Mapping[str, Any], episodes: list[dict], verify: bool,
               images: observations.Observations | None = None) -> list[Branch]:
    json_path, h5_path = root / entry["json"], root / entry["h5"]
    if not h5_path.is_file():
        raise AuditSetError(f"{h5_path}: file is missing")
    branches = []
    try:
        with h5py.File(h5_path, "r") as f:
            for meta in episodes:
                key = f"traj_{meta['episode_id']}"
                require(key in f, h5_path, f"{key} is missing (truncated or mismatched with {json_path.name})")
                group, where = hdf5.member(f, key, str(h5_path)), f"{h5_path}: {key}"
                if verify:
                    arrays = dict(hdf5.read_group(group, where))
                    if data_sha256(arrays) != meta.get("data_sha256"):
                        raise AuditSetError(f"{h5_path}: {key} does not match its data hash (corrupted or edited)")
                    arrays["__complete__"] = np.ones(1, bool)
                else:
                    arrays = hdf5.read_present(group, (*CORE_ARRAYS, SOURCE_ACTIONS), where)  # source: converted
                    require(set(CORE_ARRAYS) <= set(arrays), h5_path, f"{key} lacks {CORE_ARRAYS}")
                branches.append(Branch(env_id, meta, arrays, (h5_path, key), images))
    except OSError as exc:
        raise AuditSetError(f"{h5_path}: cannot read HDF5 ({exc}); the file is corrupted or truncated") from exc
    return branches


def resolve_set_path(path: str | os.PathLike | None) -> Path:
    """A set's directory: `reference` (or None) names the shipped set, anything else is a path."""
    if path is not None and not str(path).strip():
        raise AuditSetError(f"the set path {str(path)!r} is empty: name a set folder, or `{REFERENCE_NAME}` for the "
                            "shipped set (leaving the option out also means the shipped set)")
    return REFERENCE_SET if path is None or str(path) == REFERENCE_NAME else Path(path)


def set_label(path: str | os.PathLike) -> str:
    """`reference` for the shipped set, else the path relative to the working directory (no machine paths)."""
    path = Path(path)
    if path.resolve() == REFERENCE_SET.resolve():
        return REFERENCE_NAME
    return os.path.relpath(path) if path.is_absolute() else str(path)


DEFAULT_STAMPS = Path("<the cache folder>")
_SCHEMA_CHECKED = {REFERENCE_CONTENT_HASH}  # content hashes whose episode entries passed the schema checks


def load(path: str | os.PathLike | None = None, verify: bool = True,
         stamp_cache: Path | None = DEFAULT_STAMPS) -> AuditSet:
    """Load an audit set directory and check its content hash over data hashes and metadata.

    With `verify` (the default), every trajectory file is checked against its data hashes (≈ 3 s for the reference
    set) unless a verification stamp in `stamp_cache` (default: the cache folder; None: no stamps) shows the same
    file was verified before (≈ 0.5 s). Without `verify`, data hashes are not checked and the set says so
    (`AuditSet.verified`), so no score cache is keyed by it.
    """
    root = resolve_set_path(path)
    outputs.recover(root)  # a writer killed between the swap's renames: its old set is restored
    partial = root.with_name(root.name + ".partial")
    hint = f"; an unfinished build is in {partial}, re-run `wmaudit build` to finish it" if partial.exists() else ""
    if not root.is_dir():
        raise AuditSetError(f"{root}: no audit set here (not a directory){hint}")
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise AuditSetError(f"{manifest_path}: file is missing (not a complete audit set){hint}")
    manifest = read_json(manifest_path)
    require(isinstance(manifest, dict), manifest_path, "not a JSON object")
    require(manifest.get("schema") == AUDIT_SET_SCHEMA, manifest_path,
            f"schema {manifest.get('schema')!r}, this version reads schema {AUDIT_SET_SCHEMA}")
    check_document(manifest, schema.MANIFEST, str(manifest_path), AuditSetError)
    files = manifest["files"]
    all_episodes = {env_id: read_episodes(root, env_id, entry) for env_id, entry in files.items()}
    if content_hash(manifest, all_episodes) != manifest["content_hash"]:
        raise AuditSetError(f"{manifest_path}: content hash mismatch: the manifest or an episode entry was edited")
    stamp_dir = cache_dir() if stamp_cache is DEFAULT_STAMPS else stamp_cache
    stamp = stamps.read(stamp_dir, manifest["content_hash"])
    if not stamp and manifest["content_hash"] not in _SCHEMA_CHECKED:  # a stamp, the shipped set's hash or an
        for env_id, entry in files.items():  # earlier load in this process: the content hash says they were checked
            check_episodes(root, entry, all_episodes[env_id])
        _SCHEMA_CHECKED.add(manifest["content_hash"])
    branches, verified = [], {}
    images = _observations(root, manifest)
    for env_id, entry in files.items():
        trusted = verify and stamps.already_verified(root / entry["h5"], stamp.get(entry["h5"]))
        branches += _load_task(root, env_id, entry, all_episodes[env_id], verify and not trusted, images)
        if verify:
            verified[entry["h5"]] = stamp[entry["h5"]] if trusted else stamps.record(root / entry["h5"])
    _check_splits(manifest_path, branches)
    if verify and verified != stamp:
        stamps.write(stamp_dir, manifest["content_hash"], verified)
    return AuditSet(root, manifest, branches, verified=verify, images=images)


def _observations(root: Path, manifest: Mapping[str, Any]) -> observations.Observations | None:
    """The set's start images, if it has any (their files are opened only when an image is read)."""
    entry = manifest.get(observations.MANIFEST_KEY)
    return None if entry is None else observations.Observations(root, entry, set_label(root))


def _check_splits(path: Path, branches: list[Branch]) -> None:
    """Every branch of a unit shares its split, a unit has one positive branch; random failures are train-only."""
    unit_split: dict[str, str] = {}
    positives: dict[str, int] = {}
    for b in branches:
        if b.role == "positive":
            require(positives.setdefault(b.unit_id, b.episode_id) == b.episode_id, path,
                    f"unit {b.unit_id} has two positive branches (episodes {positives[b.unit_id]} and "
                    f"{b.episode_id}); a unit has one valid branch")
        require(b.role in ROLES, path, f"episode {b.unit_id}/{b.episode_id} has unknown role {b.role!r}")
        require(b.split in SPLITS, path, f"episode {b.unit_id}/{b.episode_id} has unknown split {b.split!r}")
        if b.role == "random_failure":
            require(b.split == "train", path, f"random failure {b.unit_id}/{b.episode_id} is not in train")
            continue
        require(unit_split.setdefault(b.unit_id, b.split) == b.split, path, f"unit {b.unit_id} crosses splits")
