"""The builder: expert → operators → simulator replay → admission → splits → audit set on disk.

Work is independent per (task, seed), runs in worker processes (the CPU backend allows one env per
process), and every finished unit is saved as a shard in `<out>.partial/`, so a killed build resumes
where it stopped. The set is assembled and swapped into place only when every unit is done.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from worldmodel_audit.core.defaults import BASES_PER_TASK, FRAGILITY_DRAWS, MAX_SEED, SIM_BACKEND, TASKS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import atomic_path, write_text
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.provenance import library_versions
from worldmodel_audit.dataset import admission, outputs, writing
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.admission import Candidate, Exclusion, UnitDecision
from worldmodel_audit.dataset.fragility import Probe, fragile
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import batch_size, simulator_for
from worldmodel_audit.sim.rollout import Rollout
from worldmodel_audit.sim.simulator import RESET_OPTIONS, Simulator
from worldmodel_audit.tasks import Task, get_task
from worldmodel_audit.tasks.plan import Plan

SPLIT_FRACTIONS = (0.70, 0.16, 0.14)  # 50 bases per task -> 35/8/7 units
RANDOM_ATTEMPTS = 5


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines the data of a build (the worker count does not)."""

    tasks: tuple[str, ...] = TASKS
    bases_per_task: int = BASES_PER_TASK
    first_seed: int = 0
    split_fractions: tuple[float, float, float] = SPLIT_FRACTIONS
    random_failures_per_task: int | None = None  # default: one per base
    sim_backend: str = SIM_BACKEND
    fragility_draws: int = FRAGILITY_DRAWS  # perturbed-start replays of each admitted branch (0: none)

    def __post_init__(self) -> None:
        if self.bases_per_task < 1:
            raise AuditError("--bases-per-task must be at least 1")
        if self.fragility_draws < 0:
            raise AuditError(f"--fragility-draws must be at least 0, got {self.fragility_draws}")
        if self.first_seed < 0:
            raise AuditError(f"--first-seed must be at least 0 (seeds are non-negative), got {self.first_seed}")
        if self.first_seed > MAX_SEED:
            raise AuditError(f"--first-seed must be at most {MAX_SEED} (2**32 - 1, what resets take), got "
                             f"{self.first_seed}")
        if self.random_failures_per_task is not None and self.random_failures_per_task < 0:
            raise AuditError(f"--random-failures-per-task must be at least 0, got {self.random_failures_per_task}")
        if len(self.split_fractions) != 3 or abs(sum(self.split_fractions) - 1.0) > 1e-9:
            raise AuditError("split fractions must be three numbers summing to 1")
        for env_id in self.tasks:
            get_task(env_id)

    @property
    def random_failures(self) -> int:
        n = self.random_failures_per_task
        return self.bases_per_task if n is None else n

    def to_json(self) -> dict[str, Any]:
        """The hashed build record (the plan `verify` checks a set's completeness against): each applicable
        operator's build grid and the operators of each task."""
        operators = {name: [dict(p) for p in get_operator(name).build_grid]
                     for env_id in self.tasks for name in get_task(env_id).operators}
        return {**asdict(self), "tasks": list(self.tasks), "split_fractions": list(self.split_fractions),
                "random_failures_per_task": self.random_failures, "operators": operators,
                "task_operators": {env_id: list(get_task(env_id).operators) for env_id in self.tasks}}


# ---- shards: one small file per finished job, written atomically ------------------------------


def _save_shard(path: Path, meta: dict[str, Any], branches: list[dict[str, np.ndarray]]) -> None:
    arrays = {f"{i}/{k}": v for i, b in enumerate(branches) for k, v in b.items()}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _load_shard(path: Path) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]] | None:
    """A finished shard, or None when it is missing or unreadable (then the job runs again)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(z["__meta__"].tobytes())
            branches: list[dict[str, np.ndarray]] = [{} for _ in meta["branches"]]
            for key in z.files:
                if key != "__meta__":
                    i, name = key.split("/", 1)
                    branches[int(i)][name] = z[key]
    except (OSError, ValueError, KeyError, json.JSONDecodeError, zlib.error, EOFError, zipfile.BadZipFile):
        return None
    return meta, branches


# ---- jobs (run in worker processes) ------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    kind: str  # "unit" | "random"
    env_id: str
    seed: int
    index: int = 0  # which random failure of this seed
    sim_backend: str = "cpu"
    fragility_draws: int = FRAGILITY_DRAWS

    def shard(self, root: Path) -> Path:
        name = f"seed_{self.seed:06d}" + (f"_r{self.index}" if self.kind == "random" else "")
        return root / ("units" if self.kind == "unit" else "random") / self.env_id / f"{name}.npz"


def _branch_meta(role: str, rollout: Rollout, operator: str | None = None, family: str | None = None,
                 params: dict | None = None, plan: Plan | None = None) -> dict[str, Any]:
    return {"role": role, "operator": operator, "family": family, "params": dict(params or {}),
            "success": rollout.succeeded, "init_state_sha256": rollout.init_state_sha256,
            "goal": [float(x) for x in rollout.goal], "phases": plan.to_json() if plan else None}


def run_unit(sim: Any, task: Task, seed: int, draws: int = FRAGILITY_DRAWS) -> tuple[UnitDecision, Plan]:
    """Expert plan, positive replay, the trivial-base check, every operator over its build grid, then the fragility
    check of what was admitted (`draws` perturbed starts per branch)."""
    return run_units(sim, task, [seed], draws)[0]


def run_units(sim: Any, task: Task, seeds: list[int], draws: int = FRAGILITY_DRAWS) -> list[tuple[UnitDecision, Plan]]:
    """`run_unit` for several seeds, each simulator stage replayed as one batch (the GPU backend's parallel envs)."""
    plans = sim.run_experts(seeds)
    positives = sim.replay_many(seeds, [p.actions for p in plans])
    ok = [i for i, r in enumerate(positives) if r.succeeded]
    nulls = dict(zip(ok, sim.replay_many([seeds[i] for i in ok], [task.null_actions() for _ in ok]), strict=True))
    decisions = [admission.decide_base(task.env_id, seed, positives[i], nulls.get(i)) for i, seed in enumerate(seeds)]
    pending: list[tuple[int, str, str, dict, np.ndarray]] = []
    for i, (seed, decision, plan) in enumerate(zip(seeds, decisions, plans, strict=True)):
        if decision.positive is None:
            continue
        for name in task.operators:
            op = get_operator(name)
            for params in op.build_grid:
                if not op.applies_to(plan):
                    decision.exclusions.append(Exclusion(task.env_id, seed, admission.NOT_APPLICABLE, name, params))
                    continue
                pending.append((i, name, op.family, dict(params),
                                op.apply(plan, params, positives[i].obs[0], positives[i].goal)))
    rollouts = sim.replay_many([seeds[p[0]] for p in pending], [p[4] for p in pending])
    candidates: dict[int, list[Candidate]] = {i: [] for i in range(len(seeds))}
    for (i, name, family, params, _), rollout in zip(pending, rollouts, strict=True):
        candidates[i].append(Candidate(name, family, params, rollout))
    decisions = [admission.admit_candidates(d, candidates[i]) if d.positive is not None else d
                 for i, d in enumerate(decisions)]
    return list(zip(drop_fragile(sim, decisions, draws), plans, strict=True))


def drop_fragile(sim: Any, decisions: list[UnitDecision], draws: int) -> list[UnitDecision]:
    """Replay every admitted branch from perturbed starts (one batch) and exclude the fragile ones (B_fragile)."""
    probes: list[Probe] = []
    for d in decisions:
        if d.admitted:
            start = d.positive.first_state()
            probes.append(Probe(d.seed, d.positive.actions, start, True, "positive"))
            probes += [Probe(d.seed, c.rollout.actions, start, False, "negative", c.operator, dict(c.params))
                       for c in d.negatives]
    flags = iter(fragile(sim, probes, draws))
    out = []
    for d in decisions:
        if d.admitted:
            positive_flag, negative_flags = next(flags), [next(flags) for _ in d.negatives]
            d = admission.drop_fragile(d, positive_flag, negative_flags)
        out.append(d)
    return out


def random_actions(task: Task, seed: int, index: int, attempt: int) -> np.ndarray:
    """Uniform random actions, seeded explicitly by (task, seed, index, attempt)."""
    rng = np.random.default_rng([zlib.crc32(task.env_id.encode()), seed, index, attempt])
    return rng.uniform(-1.0, 1.0, (task.horizon, task.action_dim)).astype(np.float32)


def run_randoms(sim: Any, task: Task, jobs: list[Job]) -> list[tuple[list[dict], list[dict], list[Exclusion]]]:
    """Up to RANDOM_ATTEMPTS random action sequences per job until one fails; every attempt round is one batch."""
    out: list[tuple[list[dict], list[dict], list[Exclusion]]] = [([], [], []) for _ in jobs]
    waiting = list(range(len(jobs)))
    for attempt in range(RANDOM_ATTEMPTS):
        rollouts = sim.replay_many([jobs[i].seed for i in waiting],
                                   [random_actions(task, jobs[i].seed, jobs[i].index, attempt) for i in waiting])
        failed = [(i, r) for i, r in zip(waiting, rollouts, strict=True) if not r.succeeded]
        flagged = fragile(sim, [Probe(jobs[i].seed, r.actions, r.first_state(), False, "random_failure", None,
                                      {"attempt": attempt}) for i, r in failed], jobs[0].fragility_draws)
        flaky = {i for (i, _), flag in zip(failed, flagged, strict=True) if flag}
        still = []
        for i, rollout in zip(waiting, rollouts, strict=True):
            metas, arrays, exclusions = out[i]
            if rollout.succeeded or i in flaky:
                reason = admission.RANDOM_SUCCEEDED if rollout.succeeded else admission.B_FRAGILE
                exclusions.append(Exclusion(task.env_id, jobs[i].seed, reason, None, {"attempt": attempt}))
                still.append(i)
            else:
                metas.append(_branch_meta("random_failure", rollout, params={"attempt": attempt}))
                arrays.append(fmt.rollout_arrays(rollout))
        waiting = still
        if not waiting:
            break
    return out


def _unit_shard(decision: UnitDecision, plan: Plan) -> tuple[list[dict], list[dict], list[Exclusion]]:
    metas, arrays = [], []
    if decision.admitted:
        metas.append(_branch_meta("positive", decision.positive, plan=plan))
        arrays.append(fmt.rollout_arrays(decision.positive))
        for c in decision.negatives:
            metas.append(_branch_meta("negative", c.rollout, c.operator, c.family, dict(c.params)))
            arrays.append(fmt.rollout_arrays(c.rollout))
    return metas, arrays, decision.exclusions


def _run_jobs(jobs: tuple[Job, ...], root: Path, num_envs: int = 1) -> tuple[tuple[Job, ...], int]:
    """Run a group of jobs of one kind and task, batched on one simulator, and save one shard per job;
    returns the jobs and the simulator steps they took."""
    env_id, kind = jobs[0].env_id, jobs[0].kind
    if any(j.env_id != env_id or j.kind != kind for j in jobs):
        raise AuditError("a job group must share its task and kind")
    sim = simulator_for(env_id, jobs[0].sim_backend, num_envs)
    before = sim.steps_taken
    task = get_task(env_id)
    if kind == "unit":
        shards = [_unit_shard(d, plan) for d, plan in run_units(sim, task, [j.seed for j in jobs],
                                                                   jobs[0].fragility_draws)]
    else:
        shards = run_randoms(sim, task, list(jobs))
    for job, (metas, arrays, exclusions) in zip(jobs, shards, strict=True):
        meta = {"job": asdict(job), "branches": metas, "exclusions": [e.to_json() for e in exclusions]}
        _save_shard(job.shard(root), meta, arrays)
    return jobs, sim.steps_taken - before


def _run_job(job: Job, root: Path) -> tuple[Job, int]:
    """Run one job and save its shard; returns the job and the simulator steps it took."""
    jobs, steps = _run_jobs((job,), root)
    return jobs[0], steps


def _run_jobs_star(args: tuple[tuple[Job, ...], Path, int]) -> tuple[tuple[Job, ...], int]:
    return _run_jobs(*args)


def job_groups(jobs: list[Job], size: int) -> list[tuple[Job, ...]]:
    """Consecutive jobs of one (kind, task), at most `size` to a group: one simulator batch each."""
    groups: list[list[Job]] = []
    for job in jobs:
        last = groups[-1] if groups else None
        if last and len(last) < size and (last[0].kind, last[0].env_id) == (job.kind, job.env_id):
            last.append(job)
        else:
            groups.append([job])
    return [tuple(g) for g in groups]


# ---- orchestration -----------------------------------------------------------------------------


@dataclass
class BuildStats:
    """What a build did: simulator steps taken now, shards reused from an earlier run, wall time."""

    steps: int = 0
    jobs_run: int = 0
    jobs_reused: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds else 0.0


class Builder:
    """Runs a build into `<out>.partial/`, then assembles and swaps the finished set into `out`."""

    def __init__(self, config: BuildConfig, out: str | os.PathLike, workers: int = 1, progress: bool | None = None,
                 executor: str = "local", address: str | None = None, num_envs: int | None = None):
        self.config = config
        self.num_envs = batch_size(config.sim_backend, num_envs)
        self.out = Path(out)
        self.partial = self.out.with_name(self.out.name + ".partial")
        self.workers = max(1, int(workers))
        self.executor, self.address = executor, address
        self.progress = progress
        self.stats = BuildStats()
        self._shards: dict[Job, tuple[dict, list]] = {}

    def run(self) -> Path:
        start = time.perf_counter()
        with outputs.writing(self.out):  # one build of `out` at a time, from its partial folder to the swap
            outputs.require_replaceable(self.out)  # before any work: an output path that is not ours is never replaced
            self._prepare_partial()
            with make_executor(self.executor, self.workers, self.address) as execute:
                bases = self._collect_bases(execute)
                splits = self._assign_splits(bases)
                randoms = self._collect_random(execute, bases, splits)
            self._assemble(bases, splits, randoms)
            shutil.rmtree(self.partial, ignore_errors=True)
        self.stats.seconds = time.perf_counter() - start
        return self.out

    # -- setup

    def _prepare_partial(self) -> None:
        config_path = self.partial / "config.json"
        wanted = self.config.to_json()
        if config_path.exists():
            if json.loads(config_path.read_text()) != wanted:
                raise AuditError(f"{self.partial} holds an unfinished build with other settings; "
                                 "re-run with the same arguments, or delete that folder to start over")
            return
        write_text(config_path, json.dumps(wanted, indent=1))

    # -- running jobs

    def _run_all(self, execute: Any, jobs: list[Job], bar: tqdm) -> None:
        todo = []
        for job in jobs:
            shard = _load_shard(job.shard(self.partial))
            if shard is None:
                todo.append(job)
            else:
                self._shards[job] = shard
                self.stats.jobs_reused += 1
                bar.update()
        groups = [(g, self.partial, self.num_envs) for g in job_groups(todo, self.num_envs)]
        for done, steps in execute.map(_run_jobs_star, groups):
            for job in done:
                shard = _load_shard(job.shard(self.partial))
                if shard is None:
                    raise AuditError(f"a worker finished {job} but its shard cannot be read back")
                self._shards[job] = shard
                self.stats.jobs_run += 1
                bar.update()
            self.stats.steps += steps

    def _job(self, kind: str, env_id: str, seed: int, index: int = 0) -> Job:
        return Job(kind, env_id, seed, index, self.config.sim_backend, self.config.fragility_draws)

    def _bar(self, desc: str, total: int) -> tqdm:
        return progress_bar(total=total, desc=desc, unit="job", enabled=self.progress)

    def _collect_bases(self, execute: Any) -> dict[str, list[int]]:
        """Schedule seeds in waves until each task has `bases_per_task` admitted, distinct bases."""
        cfg = self.config
        next_seed = dict.fromkeys(cfg.tasks, cfg.first_seed)
        chosen: dict[str, list[int]] = {}
        with self._bar("build units", cfg.bases_per_task * len(cfg.tasks)) as bar:
            while True:
                chosen = {t: self._chosen(t, next_seed[t]) for t in cfg.tasks}
                missing = {t: cfg.bases_per_task - len(c) for t, c in chosen.items() if len(c) < cfg.bases_per_task}
                if not missing:
                    break
                wave = []
                for t, n in missing.items():
                    extra = n + max(1, n // 8)
                    if next_seed[t] + extra - 1 > MAX_SEED:
                        raise AuditError(f"{t}: no {cfg.bases_per_task} admitted bases among seeds from "
                                         f"{cfg.first_seed} to {MAX_SEED} (2**32 - 1, the last seed a reset takes)")
                    wave += [self._job("unit", t, s) for s in range(next_seed[t], next_seed[t] + extra)]
                    next_seed[t] += extra
                bar.total = max(bar.total, bar.n + len(wave))
                self._run_all(execute, wave, bar)
        return chosen

    def _chosen(self, env_id: str, end_seed: int) -> list[int]:
        """The first `bases_per_task` admitted bases with distinct initial states among seeds < end_seed."""
        admitted = []
        for seed in range(self.config.first_seed, end_seed):
            meta, _ = self._shards[self._job("unit", env_id, seed)]
            if meta["branches"]:
                admitted.append((seed, meta["branches"][0]["init_state_sha256"]))
        kept, _ = admission.first_of_each_start(admitted)
        return kept[: self.config.bases_per_task]

    def _assign_splits(self, bases: dict[str, list[int]]) -> dict[str, dict[int, str]]:
        return {t: admission.assign_splits(seeds, self.config.split_fractions, zlib.crc32(t.encode()))
                for t, seeds in bases.items()}

    def _collect_random(self, execute: Any, bases: dict[str, list[int]],
                        splits: dict[str, dict[int, str]]) -> dict[str, list[Job]]:
        """Random failures from the train units' seeds, round robin, `random_failures_per_task` per task."""
        jobs: dict[str, list[Job]] = {}
        for t, seeds in bases.items():
            train = [s for s in seeds if splits[t][s] == "train"]
            n = self.config.random_failures if train else 0
            jobs[t] = [self._job("random", t, train[i % len(train)], i // len(train))
                       for i in range(n)]
        flat = [j for js in jobs.values() for j in js]
        with self._bar("random failures", len(flat)) as bar:
            self._run_all(execute, flat, bar)
        return jobs

    # -- assembly

    def _considered_exclusions(self, env_id: str, bases: list[int]) -> list[dict]:
        """Exclusions among all seeds up to the last chosen base (later seeds were not needed)."""
        last = max(bases)
        out = []
        admitted = []
        for seed in range(self.config.first_seed, last + 1):
            meta, _ = self._shards[self._job("unit", env_id, seed)]
            out += meta["exclusions"]
            if meta["branches"]:
                admitted.append((seed, meta["branches"][0]["init_state_sha256"]))
        _, repeated = admission.first_of_each_start(admitted)
        out += [Exclusion(env_id, s, admission.B_SPLIT).to_json() for s in repeated]
        return out

    def _assemble(self, bases: dict[str, list[int]], splits: dict[str, dict[int, str]],
                  randoms: dict[str, list[Job]]) -> None:
        tasks_out, excluded = {}, []
        for env_id in self.config.tasks:
            task = get_task(env_id)
            items: list[tuple[dict, dict]] = []
            for seed in bases[env_id]:
                meta, arrays = self._shards[self._job("unit", env_id, seed)]
                for b, a in zip(meta["branches"], arrays, strict=True):
                    items.append((self._episode(task, seed, splits[env_id][seed], b, len(items)), a))
            for job in randoms[env_id]:
                meta, arrays = self._shards[job]
                excluded += meta["exclusions"]
                for b, a in zip(meta["branches"], arrays, strict=True):
                    items.append((self._episode(task, job.seed, "train", b, len(items)), a))
            excluded += self._considered_exclusions(env_id, bases[env_id])
            env_kwargs = Simulator(task, sim_backend=self.config.sim_backend, num_envs=self.num_envs).env_kwargs
            tasks_out[env_id] = (writing.trajectory_json(env_id, env_kwargs, task.horizon, []), items)
        manifest = {"complete": True, "build": self.config.to_json(), "versions": library_versions(),
                    **summarize([m for _, items in tasks_out.values() for m, _ in items], excluded)}
        writing.write(self.out, manifest, {t: (doc, items) for t, (doc, items) in tasks_out.items()})

    @staticmethod
    def _episode(task: Task, seed: int, split: str, branch: dict, episode_id: int) -> dict[str, Any]:
        role = branch["role"]
        return {"episode_id": episode_id, "episode_seed": seed, "control_mode": task.control_mode,
                "elapsed_steps": task.horizon, "reset_kwargs": {"seed": seed, "options": dict(RESET_OPTIONS)},
                "success": branch["success"], "unit_id": unit_id(task.env_id, seed), "role": role,
                "operator": branch["operator"], "family": branch["family"], "params": branch["params"],
                "split": split, "init_state_sha256": branch["init_state_sha256"], "goal": branch["goal"],
                "phases": branch["phases"]}


def unit_id(env_id: str, seed: int) -> str:
    """Readable, stable unit id, e.g. StackCube-v1-seed0042."""
    return f"{env_id}-seed{seed:04d}"


def build(config: BuildConfig, out: str | os.PathLike, **options: Any) -> Path:
    """Build the set `config` describes into `out` (resumable); `options` go to `Builder` (workers, executor, ...)."""
    return Builder(config, out, **options).run()
