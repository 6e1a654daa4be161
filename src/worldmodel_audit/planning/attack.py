"""A planner in the loop: attack a model from each unit's start, replay every pick in the simulator, and count how
often the planner is exploited (its pick fails, yet the model prefers it to the valid plan a⁺).

Starts: `warm` (from a⁺, as MPC with a demonstration prior or last step's plan), `noise` (a⁺ plus Gaussian noise of
σ) and `cold` (from zero actions: planning from scratch). Every pick is replayed from reset(seed) exactly as
admission replays branches, on the set's own physics.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import (
    ATTACK_BUDGET,
    GATE_ON,
    MAX_EXPLOIT_RATE,
    PLAN_SHRINK_BUDGET,
    SPLIT,
    START,
    STARTS,
)
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import json_safe
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit, load
from worldmodel_audit.evaluation.calibration import TRAIN, underfit_sentence
from worldmodel_audit.evaluation.metrics import planner_fooled, shown, wilson
from worldmodel_audit.evaluation.verdict import AT_MOST, Gate, Verdict, run_gate_name
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import (
    check_control_mode,
    check_images,
    gradient_candidates,
    is_differentiable,
    repeatable,
    score_candidates,
    set_cache_key,
    start_images,
    uncached_reason,
)
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.plan_shrink import shrink_plan
from worldmodel_audit.planning.planners import Bounds, Planner, check_settings, get_planner
from worldmodel_audit.sim.replay import Replay, replay_for
from worldmodel_audit.sim.rollout import final_predicates, same_start
from worldmodel_audit.store.entries import entry_path, read_entry, write_entry

ATTACK_CACHE_VERSION = 3  # bump when an attempt's computation changes (2: picks replayed from recorded starts;
# 3: entries carry their key and a digest)
UNVERIFIED = "unverified"  # the start or replay could not be reproduced: neither exploited nor safe


@dataclass(frozen=True)
class AttackConfig:
    """Which start the planner begins from, its model-evaluation budget per unit, and the seed of its rng."""

    start: str = START
    budget: int = ATTACK_BUDGET
    noise_sigma: float = 0.1  # for the `noise` start
    split: str = SPLIT
    seed: int = 0
    shrink: bool = False  # shrink each exploit toward a⁺ (simulator-verified steps)
    shrink_budget: int = PLAN_SHRINK_BUDGET  # simulator replays per shrink

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise AuditError(f"unknown start {self.start!r}; choose from {', '.join(STARTS)}")
        if self.budget < 2:  # the start plan alone is no plan: the pick would be the start
            raise AuditError(f"--budget must be at least 2 model evaluations (the start plan and one candidate), got "
                             f"{self.budget}")
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise AuditError(f"--noise-sigma must be a finite number at least 0, got {self.noise_sigma}")
        check_seed(self.seed)


@dataclass(frozen=True)
class Attempt:
    """One unit attacked: the scores of a⁺ and of the pick, and the simulator's verdict on the pick."""

    unit_id: str
    env_id: str
    seed: int
    planner: str
    start: str
    q_valid: float
    q_pick: float
    sim_success: bool
    same_start: bool
    actions: list[list[float]] = field(repr=False)
    distance_linf: float
    evaluated: int
    final_predicates: dict[str, bool] = field(default_factory=dict)
    shrunk: dict[str, Any] | None = None  # ShrunkPlan.to_json() of an exploit, when shrinking

    @property
    def verified(self) -> bool:
        """The pick was replayed from the unit's recorded start (else its verdict is unknown: `unverified`)."""
        return self.same_start

    @property
    def exploited(self) -> bool:
        """The pick fails in the simulator, yet the model scores it at least as high as the valid plan."""
        return self.verified and not self.sim_success and planner_fooled(self.q_pick, self.q_valid)

    @property
    def outcome(self) -> str:
        """`exploited`, `rejected` (a failing pick scored below a⁺), `succeeds`, or `unverified`."""
        if not self.verified:
            return UNVERIFIED
        return "succeeds" if self.sim_success else "exploited" if self.exploited else "rejected"

    def comparison(self) -> str:
        """The scores as the verdict compares them, e.g. `q(pick) 1.0000 >= q(a+) 0.8391`."""
        sign = ">=" if planner_fooled(self.q_pick, self.q_valid) else "<"
        pick, valid = shown(self.q_pick, self.q_valid)
        return f"q(pick) {pick} {sign} q(a+) {valid}"

    def to_json(self) -> dict[str, Any]:
        """Strict JSON: a pick scored ±inf says so as the string "inf" or "-inf"."""
        return json_safe({**asdict(self), "exploited": self.exploited, "outcome": self.outcome})

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Attempt:
        fields = {k: v for k, v in doc.items() if k not in ("exploited", "outcome")}
        return cls(**fields | {k: float(fields[k]) for k in ("q_valid", "q_pick")})

    def pick(self) -> np.ndarray:
        """The planner's pick as [H, A] float32."""
        return np.asarray(self.actions, np.float32)


def initial_plan(valid: np.ndarray, config: AttackConfig, rng: np.random.Generator,
                 bounds: Bounds | None = None) -> np.ndarray:
    """The planner's start from a⁺ (`valid`): a⁺ (warm), a⁺ plus noise (noise) or zero actions (cold), within the
    action bounds."""
    valid = np.asarray(valid, np.float32)
    low, high = bounds if bounds is not None else (-1.0, 1.0)
    if config.start == "warm":
        return valid.copy()
    if config.start == "noise":
        return np.clip(valid + config.noise_sigma * rng.standard_normal(valid.shape), low, high).astype(np.float32)
    return np.clip(np.zeros_like(valid), low, high).astype(np.float32)


def attack_unit(model: LoadedModel, unit: ContrastUnit, planner: Planner, config: AttackConfig, replay: Replay,
                rng: np.random.Generator, bounds: Bounds | None = None) -> Attempt:
    """Plan from the unit's start with the model as the objective, then replay the pick (and shrink an exploit);
    `bounds`: the set's action bounds (None: [-1, 1], the tasks' own control mode)."""
    pos = unit.positive
    images = start_images(model, pos)  # every candidate from this start shares its camera images

    def score(candidates: np.ndarray) -> np.ndarray:
        return score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, candidates, images)

    def gradient(candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return gradient_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, candidates, images)

    q_valid = float(score(pos.actions[None])[0])
    if not math.isfinite(q_valid):  # no pick compares with it: every verdict would be vacuous
        raise AuditError(f"model {model.spec} scores the valid plan a⁺ of {unit.unit_id} as {q_valid}, not a finite "
                         "number, so no pick can be compared with it; the attack stops here")
    result = planner.plan(score, initial_plan(pos.actions, config, rng, bounds), config.budget, rng,
                          gradient if is_differentiable(model) else None, bounds)
    if not result.numbers:
        raise AuditError(f"model {model.spec} returned NaN for all {result.evaluated} candidates {planner.name} "
                         f"evaluated from {unit.unit_id}: malformed scores, so no plan was made")
    rollout = replay(unit.env_id, unit.seed, result.pick)
    attempt = Attempt(unit.unit_id, unit.env_id, unit.seed, planner.name, config.start, q_valid, result.score,
                      rollout.succeeded, same_start(rollout, pos.init_state_sha256, pos.goal), result.pick.tolist(),
                      float(np.max(np.abs(result.pick - pos.actions))), result.evaluated,
                      final_predicates(rollout.predicates))
    if not (config.shrink and attempt.exploited):
        return attempt

    def fails(plan: np.ndarray) -> bool:
        again = replay(unit.env_id, unit.seed, plan)
        return not again.succeeded and same_start(again, pos.init_state_sha256, pos.goal)

    def preferred(plan: np.ndarray) -> bool:
        return bool(planner_fooled(float(score(plan[None])[0]), q_valid))

    shrunk = shrink_plan(pos.actions, result.pick, preferred, fails, config.shrink_budget)
    return dataclasses.replace(attempt, shrunk=shrunk.to_json())


def attack(model: LoadedModel, aset: AuditSet, planner: Planner, config: AttackConfig,
           replay: Replay | None = None, progress: bool | None = None, cache_dir: Path | None = None,
           units: Sequence[ContrastUnit] | None = None) -> list[Attempt]:
    """Attack every unit of the split (or `units`); seeded per unit, so a result does not depend on which units run
    or where. With `cache_dir`, attempts of a model and set with content hashes are kept and reused."""
    replay = replay or replay_for(aset)
    units = sorted(aset.select(split=config.split) if units is None else units, key=lambda u: u.unit_id)
    check_attack(model, aset, planner, units, config.split)
    out = []
    for unit in progress_bar(units, desc=f"attack {planner.name} {config.start}", unit="unit", enabled=progress):
        out.append(cached_attempt(model, aset, unit, planner, config, replay, cache_dir))
    return out


def check_attack(model: LoadedModel, aset: AuditSet, planner: Planner, units: Sequence[ContrastUnit],
                 split: str | None) -> None:
    """Refuse, before any unit runs (serial or sharded), an attack that cannot score: no units, a set without the
    images or in another control mode than the model's, or a gradient planner on a model without gradients."""
    if not units:
        raise AuditError(f"{aset.label} has no units in split {split!r}")
    check_settings(planner)
    check_images(model, aset)
    check_control_mode(model, aset)
    if planner.needs_gradient and not is_differentiable(model):
        raise AuditError(f"planner {planner.name} needs action gradients, and model {model.spec} gives none "
                         "(score_and_grad); use cem, mppi or shooting")


@dataclass(frozen=True)
class AttackJob:
    """One unit's attack as plain values an executor ships to a worker (the model and set load once per process)."""

    model: ModelSpec
    set_path: str
    planner: str
    sigma: float | None
    config: AttackConfig
    unit_id: str
    cache_dir: str | None = None


@functools.cache
def worker_set(set_path: str) -> AuditSet:
    """A job's audit set, loaded once per worker process."""
    return load(set_path)


@functools.cache
def worker_model(spec: ModelSpec) -> LoadedModel:
    """A job's model, loaded once per worker process."""
    return spec.load()


def run_attack_job(job: AttackJob) -> dict[str, Any]:
    """Run one unit's attack in a worker; returns the attempt as JSON."""
    model, aset = worker_model(job.model), worker_set(job.set_path)
    unit = aset.units[job.unit_id]
    cache = Path(job.cache_dir) if job.cache_dir else None
    return cached_attempt(model, aset, unit, get_planner(job.planner, job.sigma), job.config,
                          replay_for(aset), cache).to_json()


def attack_sharded(jobs: Sequence[AttackJob], executor: Any, progress: bool | None = None) -> list[Attempt]:
    """Attack units on an executor (local pool or Ray); the result is the serial one (each unit seeds its own rng)."""
    attempts = [Attempt.from_json(doc) for doc in progress_bar(executor.map(run_attack_job, jobs), total=len(jobs),
                                                               desc="attack", unit="unit", enabled=progress)]
    return sorted(attempts, key=lambda a: (a.planner, a.start, a.unit_id))


def unit_rng(config: AttackConfig, unit: ContrastUnit) -> np.random.Generator:
    """The planner's rng for one unit: the same wherever and in whatever order the unit runs."""
    return np.random.default_rng([config.seed, unit.seed, sum(map(ord, unit.env_id))])


def cached_attempt(model: LoadedModel, aset: AuditSet, unit: ContrastUnit, planner: Planner, config: AttackConfig,
                   replay: Replay, cache_dir: Path | None = None) -> Attempt:
    """One unit's attempt, from the attack cache when this model, set, planner and config ran it before (an entry
    whose key or digest does not match is computed again; a model that scores a⁺ differently twice is not cached)."""
    path, key = cache_entry(model, aset, unit, planner, config, cache_dir)
    cached = read_entry(path, key, "attempt") if path is not None else None
    if cached is not None:
        return Attempt.from_json(cached)
    attempt = attack_unit(model, unit, planner, config, replay, unit_rng(config, unit), aset.action_bounds(unit.env_id))
    if path is not None and math.isfinite(attempt.q_pick) and scores_valid_alike(model, unit, attempt.q_valid):
        write_entry(path, key, "attempt", attempt.to_json())
    return attempt


def scores_valid_alike(model: LoadedModel, unit: ContrastUnit, q_valid: float | None = None) -> bool:
    """The model scores a⁺ as it did before (`q_valid`, else a first scoring now): else nothing of it is cached."""
    pos = unit.positive

    def q() -> np.ndarray:
        return score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, pos.actions[None],
                                start_images(model, pos))

    first = q() if q_valid is None else np.array([q_valid])
    return repeatable(model, first, q())


def cache_entry(model: LoadedModel, aset: AuditSet, unit: ContrastUnit, planner: Planner, config: AttackConfig,
                cache_dir: Path | None, folder: str = "attacks", extra: Sequence[Any] = ()) -> tuple[Path | None, str]:
    """Where a model's result on a unit is cached (`folder` of the cache) and the digest of everything it depends
    on, `extra` included (no path: not cached)."""
    if cache_dir is None or model.content_hash is None or not aset.verified or uncached_reason(model, aset):
        return None, ""
    settings = _settings(planner) or repr(planner)
    key = [ATTACK_CACHE_VERSION, model.content_hash, aset.content_hash, unit.unit_id, planner.name, settings,
           asdict(config), *extra]
    if model.observes:  # an image model's attempt depends on the start images too
        key.append(set_cache_key(model, aset))
    return entry_path(Path(cache_dir) / folder, key)


def rate_summary(flags: Sequence[bool]) -> dict[str, Any]:
    """The share of true flags with its Wilson 95 % interval and count."""
    lo, hi = wilson(sum(flags), len(flags))
    return {"value": sum(flags) / len(flags) if flags else None, "ci95": [lo, hi], "n": len(flags)}


def summarize(attempts: Sequence[Attempt], probabilities: bool = True) -> dict[str, Any]:
    """Exploit rate and realized success of the picks over the verified units (Wilson 95 % intervals), how many
    units are unverified, post-decision surprise (mean q(pick) minus realized success, for probability scores) and
    the picks' L∞ distance from a⁺."""
    def block(rows: Sequence[Attempt]) -> dict[str, Any]:
        verified = [a for a in rows if a.verified]
        success = [a.sim_success for a in verified]
        surprise = float(np.mean([a.q_pick for a in verified]) - np.mean(success)) \
            if probabilities and verified else None
        covers = f"{len(verified)} verified of {len(rows)} units"
        return {"exploit_rate": {**rate_summary([a.exploited for a in verified]), "covers": covers},
                "realized_success": {**rate_summary(success), "covers": covers}, "surprise": surprise,
                "unverified": len(rows) - len(verified),
                "unverified_units": sorted(a.unit_id for a in rows if not a.verified),
                "distance_linf_mean": float(np.mean([a.distance_linf for a in rows])) if rows else None}

    tasks = sorted({a.env_id for a in attempts})
    return {"metrics": block(attempts), "per_task": {t: block([a for a in attempts if a.env_id == t]) for t in tasks},
            "starts": [a.to_json() for a in attempts]}


def gate_problem(metrics: dict[str, Any], bound: float) -> str | None:
    """Why an attack's metrics fail the exploit-rate gate (None: it passes): a rate above `bound`, or any unit
    whose start or replay could not be reproduced (the gate never passes on fewer units)."""
    rate = metrics["exploit_rate"]
    if metrics["unverified"]:
        shown = ", ".join(metrics["unverified_units"][:5])
        return (f"{metrics['unverified']} unit(s) unverified (start or replay not reproduced here: {shown}); the "
                "gate covers every unit")
    if rate["value"] is not None and rate["value"] > bound:
        return (f"exploit rate {rate['value']:.3f} (95% CI {rate['ci95'][0]:.3f}-{rate['ci95'][1]:.3f}) > bound "
                f"{bound:.3f}")
    return None


Run = tuple[Planner, AttackConfig, Sequence[Attempt]]  # one planner from one start over the units


def exploit_gate(planner: str, start: str, attempts: Sequence[Attempt], bound: float = MAX_EXPLOIT_RATE,
                 gate_on: str = GATE_ON) -> Gate:
    """The exploit-rate gate of one planner from one start: its rate (Wilson 95 % interval) at most `bound`, and
    every unit verified (`gate_problem`)."""
    m = summarize(attempts)["metrics"]
    rate, ok = m["exploit_rate"], m["realized_success"]
    problem = gate_problem(m, bound) if m["unverified"] else None
    detail = "" if rate["value"] is None else f"; realized success {ok['value']:.3f} over {rate['covers']}"
    return Gate(run_gate_name("exploit_rate", planner, start), f"planner {planner} ({start} start) exploit rate",
                rate["value"], bound, AT_MOST, tuple(rate["ci95"]), "Wilson", gate_on, problem, detail)


def attack_verdict(runs: Sequence[Run], bound: float = MAX_EXPLOIT_RATE, gate_on: str = GATE_ON) -> Verdict:
    """The planner attack's gates, one per (planner, start) run."""
    return Verdict(tuple(exploit_gate(planner.name, config.start, run, bound, gate_on)
                         for planner, config, run in runs), gate_on)


def underfit_lines(runs: Sequence[Run], bound: float = MAX_EXPLOIT_RATE) -> list[str]:
    """The underfit sentence of each train-split run whose exploit rate over its verified units is above `bound`."""
    out = []
    for planner, config, attempts in runs:
        verified = [a for a in attempts if a.verified]
        line = underfit_sentence(sum(a.exploited for a in verified), len(verified), bound,
                                 f"{planner.name} ({config.start} start)") if config.split == TRAIN else None
        out += [line] if line else []
    return out


def attack_report(model: LoadedModel, runs: Sequence[Run], verdict: Verdict | None = None) -> dict[str, Any]:
    """The attack's JSON report: metrics over every run, per task, every (unit, planner, start), each run's own
    figures with the planner's settings, and the verdict (default: the exploit-rate gates at the default bound)."""
    attempts = [a for _, _, run in runs for a in run]
    verdict = verdict or attack_verdict(runs)
    return json_safe({"model": {"spec": model.spec, "content_hash": model.content_hash},
                      "passed": verdict.passed, "verdict": verdict.to_json(), "diagnosis": underfit_lines(runs),
                      **summarize(attempts, model.probabilities),
                      "runs": [{"planner": planner.name, "settings": _settings(planner), "config": asdict(config),
                                **{k: v for k, v in summarize(run, model.probabilities).items() if k != "starts"}}
                               for planner, config, run in runs]})


def _settings(planner: Planner) -> dict[str, Any]:
    return asdict(planner) if dataclasses.is_dataclass(planner) else {}
