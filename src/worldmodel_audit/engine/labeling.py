"""The data engine: labels where the planner goes, from fresh starts, for any model the audit loads.

For each fresh seed (never a seed or a start of the shipped val/test units, nor of a set named to exclude), the
task's expert gives a⁺, admitted as the builder admits a base (it succeeds on replay, holding still does not, its
label survives perturbed starts). Each planner then maximises the model's score from each start kind (warm, cold,
noise); the simulator labels its pick and the next-best distinct candidates it evaluated (`labels` per run, the
pick first), each replayed from the base's recorded start. A failing label becomes a negative of the base's unit (a
pair for the ranking loss), a succeeding one a positive of a unit of its own. The result is an audit set whose units
are all of split `mined`: `wmaudit show` and `replay` read it, `wmaudit train --mined` trains on it, and its
`<EnvId>.h5` + `<EnvId>.json` files are ManiSkill trajectory files a user's own loop reads.

Work is one job per (task, seed), saved as a shard in `<out>.partial/` as it finishes, so a killed run resumes
where it stopped and gives the same set; jobs run on any executor (local pool, Ray), each worker loading the model
once.
"""

from __future__ import annotations

import json
import math
import shutil
import time
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import (
    ATTACK_BUDGET,
    FRAGILITY_DRAWS,
    MINE_BASES_PER_TASK,
    MINE_FIRST_SEED,
    MINE_LABELS,
    MINE_PLANNERS,
    MINE_STARTS,
    STARTS,
    TASKS,
)
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import write_text
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.provenance import library_versions
from worldmodel_audit.dataset import admission, outputs, writing
from worldmodel_audit.dataset import build as _build
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.fragility import Probe, fragile
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.evaluation.metrics import planner_fooled
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import gradient_candidates, is_differentiable, score_candidates
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.attack import AttackConfig, initial_plan
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.sim.rollout import Rollout, final_predicates
from worldmodel_audit.sim.simulator import RESET_OPTIONS, Simulator
from worldmodel_audit.tasks import get_task

MINED_FAMILY = "planner"  # a mined label's family, as a planner counterexample's


@dataclass(frozen=True)
class MineConfig:
    """What a mining run labels: which tasks and fresh seeds, which planners from which starts, how many labels a
    run, on what budget. Plain values only, so any executor ships it."""

    tasks: tuple[str, ...] = TASKS
    planners: tuple[str, ...] = MINE_PLANNERS
    starts: tuple[str, ...] = MINE_STARTS
    first_seed: int = MINE_FIRST_SEED
    bases_per_task: int = MINE_BASES_PER_TASK
    labels: int = MINE_LABELS  # per (base, planner, start): the pick and the next-best distinct candidates
    budget: int = ATTACK_BUDGET  # model evaluations per planner run, as the attack's
    noise_sigma: float = 0.1
    seed: int = 0  # the planners' rng seed
    fragility_draws: int = FRAGILITY_DRAWS  # for each base's a⁺, as admission checks it
    sim_backend: str = "cpu"

    def __post_init__(self) -> None:
        if self.bases_per_task < 1 or self.labels < 1 or self.budget < 1:
            raise AuditError("--bases-per-task, --labels and --budget must each be at least 1")
        if self.first_seed < 0 or self.seed < 0:
            raise AuditError("seeds are non-negative")
        if self.planners and not self.starts:
            raise AuditError("name at least one start for the planners")
        for name in self.planners:
            get_planner(name)
        for start in self.starts:
            if start not in STARTS:
                raise AuditError(f"unknown start {start!r}; choose from {', '.join(STARTS)}")
        if not (np.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise AuditError(f"--noise-sigma must be a finite number >= 0, got {self.noise_sigma}")
        for env_id in self.tasks:
            get_task(env_id)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "tasks": list(self.tasks), "planners": list(self.planners),
                "starts": list(self.starts)}


@dataclass(frozen=True)
class Label:
    """One candidate the simulator labelled: where it came from, what the model thought, what happened."""

    env_id: str
    seed: int
    planner: str
    start: str
    rank: int  # 0: the planner's pick; k: its k-th next-best distinct candidate
    q: float  # the model's score of the candidate
    q_valid: float  # the model's score of a⁺ from the same start
    success: bool
    final_predicates: dict[str, bool]

    @property
    def exploit(self) -> bool:
        """A verified failure the model scores at least as high as a⁺: what the planner would have executed."""
        return not self.success and planner_fooled(self.q, self.q_valid)


@dataclass(frozen=True)
class Job:
    """One fresh seed of one task to mine: plain values an executor ships."""

    model: ModelSpec | None  # None: the bases alone (training starts), no planner labels
    config: MineConfig
    env_id: str
    seed: int
    root: str  # the run's `<out>.partial` folder
    refused: tuple[str, ...] = ()  # state hashes of starts that may not be mined (the val/test units')

    @property
    def shard(self) -> Path:
        return Path(self.root) / "shards" / self.env_id / f"seed_{self.seed:07d}.npz"


_MODELS: dict[ModelSpec, LoadedModel] = {}


def _model(spec: ModelSpec) -> LoadedModel:
    if spec not in _MODELS:
        _MODELS[spec] = spec.load()
    return _MODELS[spec]


def admit_base(sim: Simulator, seed: int, refused: Iterable[str], draws: int) -> tuple[Any, Rollout | None, str]:
    """The expert's plan from reset(seed) and its replay, admitted as a build admits a base; (plan, positive or
    None, the reason it was refused or '')."""
    task = sim.task
    plan = sim.run_expert(seed)
    positive = sim.replay(seed, plan.actions)
    if positive.init_state_sha256 in set(refused):
        return plan, None, admission.B_HELD_OUT  # the same start as a val/test unit, under another seed
    null = sim.replay(seed, task.null_actions()) if positive.succeeded else None
    decision = admission.decide_base(task.env_id, seed, positive, null)
    if decision.positive is None:
        return plan, None, decision.exclusions[0].reason
    if fragile(sim, [Probe(seed, positive.actions, positive.first_state(), True, "positive")], draws)[0]:
        return plan, None, admission.B_FRAGILE
    return plan, positive, ""


def run_job(job: Job) -> tuple[Job, list[dict[str, Any]]]:
    """Mine one fresh seed in this process and save its shard; returns the job and its labels' records."""
    cfg = job.config
    sim = simulator_for(job.env_id, cfg.sim_backend)
    plan, positive, reason = admit_base(sim, job.seed, job.refused, cfg.fragility_draws)
    # branches[0]: the base's positive, then one record per label (the layout `build._load_shard` reads back)
    meta: dict[str, Any] = {"job": {"env_id": job.env_id, "seed": job.seed}, "reason": reason, "branches": []}
    arrays: list[dict[str, np.ndarray]] = []
    if positive is not None:
        meta["branches"].append(_build._branch_meta("positive", positive, plan=plan))
        arrays.append(fmt.rollout_arrays(positive))
        labelled = _label_runs(sim, _model(job.model), cfg, job, positive) if job.model and cfg.planners else ()
        for label, rollout in labelled:
            meta["branches"].append(asdict(label) | {"init_state_sha256": rollout.init_state_sha256,
                                                     "goal": [float(x) for x in rollout.goal]})
            arrays.append(fmt.rollout_arrays(rollout))
    _build._save_shard(job.shard, meta, arrays)
    return job, meta["branches"][1:]


def _label_runs(sim: Simulator, model: LoadedModel, cfg: MineConfig, job: Job,
                positive: Rollout) -> Iterator[tuple[Label, Rollout]]:
    """Each planner from each start against the model, and every label it earns replayed from the base's start."""
    start = positive.first_state()
    obs0, goal, valid = positive.obs[0], positive.goal, positive.actions

    def score(c: np.ndarray) -> np.ndarray:
        return score_candidates(model, job.env_id, job.seed, obs0, goal, c)

    def gradient(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return gradient_candidates(model, job.env_id, job.seed, obs0, goal, c)

    q_valid = float(score(valid[None])[0])
    if not math.isfinite(q_valid):  # no label could say whether the model prefers it
        raise AuditError(f"model {model.spec} scores the expert plan a⁺ of {job.env_id} seed {job.seed} as {q_valid}, "
                         "not a finite number; nothing can be mined against it")
    for p_index, name in enumerate(cfg.planners):
        planner = get_planner(name)
        if planner.needs_gradient and not is_differentiable(model):
            raise AuditError(f"planner {name} needs action gradients, and model {model.spec} gives none")
        for s_index, kind in enumerate(cfg.starts):
            rng = np.random.default_rng([cfg.seed, job.seed, zlib.crc32(job.env_id.encode()), p_index, s_index])
            attack = AttackConfig(kind, cfg.budget, cfg.noise_sigma)
            result = planner.plan(score, initial_plan(valid, attack, rng), cfg.budget, rng,
                                  gradient if is_differentiable(model) else None, keep=cfg.labels - 1)
            if not result.numbers:
                raise AuditError(f"model {model.spec} returned NaN for all {result.evaluated} candidates {name} "
                                 f"evaluated from {job.env_id} seed {job.seed}: malformed scores, nothing to mine")
            plans = [result.pick, *(result.runners_up if result.runners_up is not None else [])]
            scores = [result.score, *(result.runner_up_scores if result.runner_up_scores is not None else [])]
            rollouts = sim.replay_many([job.seed] * len(plans), plans, [start] * len(plans))
            for rank, (q, rollout) in enumerate(zip(scores, rollouts, strict=True)):
                if rollout.init_state_sha256 != positive.init_state_sha256:
                    continue  # not the base's start: no label to learn (never seen on one machine)
                yield (Label(job.env_id, job.seed, name, kind, rank, float(q), q_valid, rollout.succeeded,
                             final_predicates(rollout.predicates)), rollout)


@dataclass
class Mined:
    """What a mining run did: labels, failures, exploits, the bases admitted and refused, and the time it took."""

    labels: int = 0
    failures: int = 0
    exploits: int = 0
    sim_calls: int = 0
    bases: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    skipped_seeds: int = 0  # fresh seeds skipped because a val/test unit (or an excluded set) uses them
    jobs_run: int = 0
    jobs_reused: int = 0
    seconds: float = 0.0
    path: Path | None = None

    @property
    def exploits_per_sim_call(self) -> float:
        return self.exploits / self.sim_calls if self.sim_calls else 0.0

    def to_json(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()} | {
            "exploits_per_sim_call": self.exploits_per_sim_call}

    def __iter__(self) -> Iterator[Label]:
        """Every label of the mined set, as `labels_of` reads it (a run's result iterates over its records)."""
        if self.path is None:
            return iter(())
        return labels_of(fmt.load(self.path))


def held_out(excluded: Sequence[fmt.AuditSet],
             audit_set: fmt.AuditSet | None = None) -> tuple[dict[str, set[int]], set[str]]:
    """The seeds (per task) and start hashes mining never uses: every val/test unit of the shipped set and of
    `audit_set` (the set the model is audited on, when another), and every unit of each set in `excluded`."""
    seeds: dict[str, set[int]] = {}
    hashes: set[str] = set()
    audited = [fmt.load(fmt.REFERENCE_SET), *([audit_set] if audit_set is not None else [])]
    units = [u for aset in audited for u in aset.units.values() if u.split in ("val", "test")]
    units += [u for aset in excluded for u in aset.units.values()]
    for u in units:
        seeds.setdefault(u.env_id, set()).add(u.seed)
        hashes.add(u.positive.init_state_sha256)
    return seeds, hashes


class Miner:
    """Runs a mining job set into `<out>.partial/` (resumable), then assembles the mined set into `out`."""

    def __init__(self, model: ModelSpec | None, config: MineConfig, out: str | Path, workers: int = 1,
                 executor: str = "local", address: str | None = None, progress: bool | None = None,
                 exclude: Sequence[fmt.AuditSet] = (), audit_set: fmt.AuditSet | None = None):
        self.spec, self.config, self.out = model, config, Path(out)
        self.partial = self.out.with_name(self.out.name + ".partial")
        self.workers, self.executor, self.address, self.progress = max(1, int(workers)), executor, address, progress
        self.exclude = list(exclude)
        # the set the model is audited on: its val/test units are never mined (the shipped set's never are)
        shipped = audit_set is not None and Path(audit_set.path).resolve() == Path(fmt.REFERENCE_SET).resolve()
        self.audit_set = None if shipped else audit_set
        self.stats = Mined()
        self._shards: dict[tuple[str, int], tuple[dict, list]] = {}

    def run(self) -> Mined:
        """Mine until every task has `bases_per_task` admitted fresh bases, write the set, and say what it did."""
        begin = time.perf_counter()
        outputs.require_replaceable(self.out)  # before any work
        if (self.spec is None) != (not self.config.planners):
            raise AuditError("mining needs a model for its planners, and a run without planners (training starts) "
                             "takes no model")
        model = self.spec.load() if self.spec is not None else None
        if model is not None:
            check_minable(model, self.config)
        self._prepare_partial(model)
        seeds, hashes = held_out(self.exclude, self.audit_set)
        with make_executor(self.executor, self.workers, self.address) as execute:
            chosen = self._collect(execute, seeds, tuple(sorted(hashes)))
        self._assemble(chosen, model)
        shutil.rmtree(self.partial, ignore_errors=True)
        self.stats.seconds, self.stats.path = time.perf_counter() - begin, self.out
        return self.stats

    def _prepare_partial(self, model: LoadedModel | None) -> None:
        record = {"config": self.config.to_json(), "model": _model_record(model)}
        if self.audit_set is not None:  # only then: a run begun before this key existed resumes as it was
            record["audit_set"] = self.audit_set.content_hash
        path = self.partial / "config.json"
        if path.exists():
            if json.loads(path.read_text()) != record:
                raise AuditError(f"{self.partial} holds an unfinished mining run with other settings or another "
                                 "model; re-run with the same arguments, or delete that folder to start over")
            return
        write_text(path, json.dumps(record, indent=1))

    def _collect(self, execute: Any, held: dict[str, set[int]], refused: tuple[str, ...]) -> dict[str, list[int]]:
        """Schedule fresh seeds in waves until each task has its bases; the chosen seeds per task, in order."""
        cfg = self.config
        next_seed = dict.fromkeys(cfg.tasks, cfg.first_seed)
        total = cfg.bases_per_task * len(cfg.tasks)
        with progress_bar(total=total, desc="mine bases", unit="base", enabled=self.progress) as bar:
            while True:
                chosen = {t: self._chosen(t, next_seed[t]) for t in cfg.tasks}
                missing = {t: cfg.bases_per_task - len(c) for t, c in chosen.items() if len(c) < cfg.bases_per_task}
                bar.n = total - sum(missing.values())
                bar.refresh()
                if not missing:
                    return chosen
                wave = []  # exactly the missing count: a refused seed costs another wave, an unused one its labels
                for t, n in missing.items():
                    while len([j for j in wave if j.env_id == t]) < n:
                        seed = next_seed[t]
                        next_seed[t] += 1
                        if seed in held.get(t, set()):
                            self.stats.skipped_seeds += 1
                            continue
                        wave.append(Job(self.spec, cfg, t, seed, str(self.partial), refused))
                self._run(execute, wave)

    def _run(self, execute: Any, jobs: list[Job]) -> None:
        todo = []
        for job in jobs:
            shard = _build._load_shard(job.shard)
            if shard is None:
                todo.append(job)
            else:
                self._shards[(job.env_id, job.seed)] = shard
                self.stats.jobs_reused += 1
        for job, _ in execute.map(run_job, todo):
            shard = _build._load_shard(job.shard)
            if shard is None:
                raise AuditError(f"a worker mined {job.env_id} seed {job.seed} but its shard cannot be read back")
            self._shards[(job.env_id, job.seed)] = shard
            self.stats.jobs_run += 1

    def _chosen(self, env_id: str, end_seed: int) -> list[int]:
        """The first admitted fresh bases with distinct starts among the seeds mined below `end_seed`."""
        admitted = [(seed, meta["branches"][0]["init_state_sha256"])
                    for (t, seed), (meta, _) in sorted(self._shards.items())
                    if t == env_id and seed < end_seed and meta["branches"]]
        kept, _ = admission.first_of_each_start(admitted)
        return kept[: self.config.bases_per_task]

    def _assemble(self, chosen: dict[str, list[int]], model: LoadedModel | None) -> None:
        tasks, refused = {}, {}
        for env_id in self.config.tasks:
            items: list[tuple[dict, dict]] = []
            last = max(chosen[env_id])
            for (t, seed), (meta, arrays) in sorted(self._shards.items()):
                if t != env_id or seed > last:
                    continue
                if meta["reason"]:
                    refused[meta["reason"]] = refused.get(meta["reason"], 0) + 1
                if seed in chosen[env_id]:
                    items += unit_items(env_id, seed, meta, arrays, len(items))
                    self._count(meta["branches"][1:])
            doc = writing.trajectory_json(env_id, Simulator(get_task(env_id), self.config.sim_backend).env_kwargs,
                                          get_task(env_id).horizon, [])
            tasks[env_id] = (doc, items)
        self.stats.bases, self.stats.refused = sum(len(c) for c in chosen.values()), refused
        metas = [m for _, items in tasks.values() for m, _ in items]
        manifest = {"complete": True, "build": {"sim_backend": self.config.sim_backend},
                    "mining": {**self.config.to_json(), "model": _model_record(model),
                               "held_out": self._held_out_text()},
                    "versions": library_versions(), **summarize(metas, [])}
        writing.write(self.out, manifest, tasks)

    def _held_out_text(self) -> str:
        """What the manifest says was never mined."""
        audited = f" and of {self.audit_set.content_hash[:16]}" if self.audit_set is not None else ""
        excluded = ", ".join(a.content_hash[:16] for a in self.exclude)
        return f"the shipped set's val/test units{audited}" + (f" and every unit of {excluded}" if excluded else "")

    def _count(self, labels: list[dict[str, Any]]) -> None:
        self.stats.labels += len(labels)
        self.stats.sim_calls += len(labels)
        self.stats.failures += sum(not lab["success"] for lab in labels)
        self.stats.exploits += sum(not lab["success"] and lab["q"] >= lab["q_valid"] for lab in labels)


def _model_record(model: LoadedModel | None) -> dict[str, Any] | None:
    """How the run's record names its model (None: a run of bases alone)."""
    return None if model is None else {"spec": model.spec, "content_hash": model.content_hash}


def unit_items(env_id: str, seed: int, meta: dict[str, Any], arrays: list[dict[str, np.ndarray]],
               first_episode: int) -> list[tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """One base's episodes: its positive, each failing label as a negative of its unit, each succeeding label as
    the positive of a unit of its own."""
    task = get_task(env_id)
    base = {"episode_seed": seed, "control_mode": task.control_mode, "elapsed_steps": task.horizon,
            "reset_kwargs": {"seed": seed, "options": dict(RESET_OPTIONS)}, "split": fmt.MINED_SPLIT}
    unit = _build.unit_id(env_id, seed)
    pos, labels = meta["branches"][0], meta["branches"][1:]
    items = [(base | {"unit_id": unit, "role": "positive", "operator": None, "family": None, "params": {},
                      "success": True, "init_state_sha256": pos["init_state_sha256"], "goal": pos["goal"],
                      "phases": pos["phases"]}, arrays[0])]
    for label, data in zip(labels, arrays[1:], strict=True):
        tag = f"planner-{label['planner']}"
        start = STARTS.index(label["start"])
        own = f"{unit}-mined-{label['planner']}-{label['start']}-{label['rank']}"
        entry = {"operator": tag, "family": MINED_FAMILY, "params": {"start": start, "rank": label["rank"]},
                 "success": label["success"], "init_state_sha256": label["init_state_sha256"], "goal": label["goal"],
                 "phases": None, "mined": {k: label[k] for k in ("planner", "start", "rank", "q", "q_valid")}}
        if label["success"]:
            items.append((base | entry | {"unit_id": own, "role": "positive", "operator": None, "family": None,
                                          "params": {}}, data))
        else:
            items.append((base | entry | {"unit_id": unit, "role": "negative"}, data))
    return [({**m, "episode_id": first_episode + i}, a) for i, (m, a) in enumerate(items)]


def check_minable(model: LoadedModel, config: MineConfig) -> None:
    """Refuse, before any work, a run that cannot score: tasks the model does not cover, a control mode other than
    the tasks' own (fresh starts are labelled there), camera images, or a gradient planner without gradients."""
    from worldmodel_audit.models.scoring import check_tasks

    check_tasks(model, set(config.tasks))
    mode = getattr(model, "control_mode", None)
    own = {get_task(t).control_mode for t in config.tasks}
    if mode is not None and {mode} != own:
        raise AuditError(f"model {model.spec} acts in {mode}; mining labels fresh starts in the tasks' own mode "
                         f"({', '.join(sorted(own))})")
    if model.observes:
        raise AuditError(f"model {model.spec} observes camera images; mining labels state-only models for now "
                         "(fresh starts carry no images)")
    for name in config.planners:
        if get_planner(name).needs_gradient and not is_differentiable(model):
            raise AuditError(f"planner {name} needs action gradients, and model {model.spec} gives none "
                             "(score_and_grad); use cem, mppi or shooting")


def mine(model: ModelSpec | str, out: str | Path, config: MineConfig | None = None, **options: Any) -> Mined:
    """Mine labels where the planners go for `model` into the set `out` (resumable); `options` go to `Miner`
    (workers, executor, address, progress, exclude). The result summarises the run and iterates over its labels."""
    spec = model if isinstance(model, ModelSpec) else ModelSpec(str(model))
    return Miner(spec, config or MineConfig(), out, **options).run()


def label_branches(mined: fmt.AuditSet) -> list[fmt.Branch]:
    """The branches of a mined set that are labels (planner picks and runners-up, not the fresh bases' a⁺)."""
    return [b for b in mined.branches if "mined" in b.meta]


def labels_of(mined: fmt.AuditSet) -> Iterator[Label]:
    """Every label of a mined set, as the run recorded it (the records `wmaudit mine` summarises)."""
    for b in label_branches(mined):
        info = b.meta["mined"]
        yield Label(b.env_id, b.seed, info["planner"], info["start"], int(info["rank"]), float(info["q"]),
                    float(info["q_valid"]), b.success, final_predicates(b.predicates))
