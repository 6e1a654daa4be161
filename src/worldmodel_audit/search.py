"""Searching operator parameters λ for new simulator-verified false successes, with Hypothesis.

The property: draw a base unit and λ, build a⁻ = T_k(a⁺, λ), replay it from reset(seed) exactly as admission
does, and — if the replay fails from the same start — score it. A false success is q(a⁻) ≥ q(a⁺) (planner
mode: the planner would pick a⁻) or q(a⁻) ≥ τ_β (threshold mode). Replays that still succeed are not negatives;
they are counted, not assumed away. Hypothesis `target`s the violation and shrinks λ toward 0.

Each example costs one simulator call (repeats are memoised), so the example budget is the call budget;
shrinking gets a budget of its own. One simulator env serves every example of a process.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from worldmodel_audit.audit_set import AuditSet
from worldmodel_audit.errors import AuditError
from worldmodel_audit.operators import Operator, get_operator
from worldmodel_audit.rollout import Rollout
from worldmodel_audit.scoring import LoadedModel, score_candidates
from worldmodel_audit.strategies import Intervention, applicable_units, interventions

MODES = ("planner", "threshold")
VACUOUS = "replay still succeeds: not a negative"
START_DIFFERS = "start differs from the valid branch's (B_reset/B_goal)"
REJECTED = "verified failure, rejected by the model"
FALSE_SUCCESS = "verified false success"
BUDGET_SPENT = "simulator budget spent"

Replay = Callable[[str, int, np.ndarray], Rollout]


class SimulatorReplay:
    """Replays through this process's simulators: single calls on a one-env simulator, `many` in batches of
    `num_envs` (on the GPU backend; the CPU backend always runs one env)."""

    def __init__(self, backend: str = "cpu", num_envs: int | None = None):
        from worldmodel_audit.build import batch_size

        self.backend, self.num_envs = backend, batch_size(backend, num_envs)

    def __call__(self, env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        from worldmodel_audit.build import simulator_for

        return simulator_for(env_id, self.backend).replay(seed, actions)

    def many(self, env_id: str, seeds: list[int], actions: list[np.ndarray]) -> list[Rollout]:
        from worldmodel_audit.build import simulator_for

        return simulator_for(env_id, self.backend, self.num_envs).replay_many(seeds, actions)


def simulator_replay(backend: str = "cpu", num_envs: int | None = None) -> Replay:
    """Replay through this process's one env per task (created on first use)."""
    return SimulatorReplay(backend, num_envs)


def violation(score_invalid: float, score_valid: float, threshold: float | None, mode: str) -> float:
    """How far q(a⁻) beats the bar, q(a⁺) or τ_β (≥ 0 is a false success); +inf when a score is not finite."""
    bar = score_valid if mode == "planner" else threshold
    v = score_invalid - float(bar if bar is not None else math.nan)
    return v if math.isfinite(v) else math.inf


@dataclass(frozen=True, eq=False)
class Evaluation:
    """One intervention replayed and scored."""

    intervention: Intervention
    rollout: Rollout = field(repr=False)
    same_start: bool
    score_valid: float
    score_invalid: float
    threshold: float | None
    mode: str

    @property
    def sim_success(self) -> bool:
        return self.rollout.succeeded

    @property
    def verified_failure(self) -> bool:
        return self.same_start and not self.sim_success

    @property
    def violation(self) -> float:
        return violation(self.score_invalid, self.score_valid, self.threshold, self.mode)

    @property
    def false_success(self) -> bool:
        return self.verified_failure and self.violation >= 0

    @property
    def outcome(self) -> str:
        if not self.same_start:
            return START_DIFFERS
        if self.sim_success:
            return VACUOUS
        return FALSE_SUCCESS if self.false_success else REJECTED


class Evaluator:
    """Replays and scores interventions, memoised by (unit, operator, λ), counting simulator calls."""

    def __init__(self, model: LoadedModel, replay: Replay, mode: str = "planner", threshold: float | None = None):
        if mode not in MODES:
            raise AuditError(f"unknown search mode {mode!r}; choose from {', '.join(MODES)}")
        if mode == "threshold" and threshold is None:
            raise AuditError("threshold mode needs the threshold τ_β")
        self.model, self.replay, self.mode, self.threshold = model, replay, mode, threshold
        self.calls = 0
        self.outcomes: Counter[str] = Counter()
        self._memo: dict[Any, Evaluation] = {}

    def cached(self, iv: Intervention) -> Evaluation | None:
        return self._memo.get(iv.key)

    def evaluate(self, iv: Intervention) -> Evaluation:
        return self.evaluate_many([iv])[0]

    def evaluate_many(self, ivs: list[Intervention]) -> list[Evaluation]:
        """Evaluate interventions, replaying the uncached ones of each task as one batch where the replay has
        a `many` method (the simulator's parallel envs), one by one otherwise."""
        new: dict[Any, Intervention] = {}
        for iv in ivs:
            if iv.key not in self._memo:
                new.setdefault(iv.key, iv)
        for env_id in dict.fromkeys(iv.unit.env_id for iv in new.values()):
            group = [iv for iv in new.values() if iv.unit.env_id == env_id]
            for iv, rollout in zip(group, self._replay_group(env_id, group), strict=True):
                self._record(iv, rollout)
        return [self._memo[iv.key] for iv in ivs]

    def _replay_group(self, env_id: str, group: list[Intervention]) -> list[Rollout]:
        many = getattr(self.replay, "many", None)
        if many is not None and len(group) > 1:
            return many(env_id, [iv.unit.seed for iv in group], [iv.actions for iv in group])
        return [self.replay(env_id, iv.unit.seed, iv.actions) for iv in group]

    def _record(self, iv: Intervention, rollout: Rollout) -> None:
        unit, pos = iv.unit, iv.unit.positive
        self.calls += 1
        same = rollout.init_state_sha256 == pos.meta["init_state_sha256"] and bool(
            np.array_equal(rollout.goal, pos.goal))
        q_valid, q_invalid = score_candidates(self.model, unit.env_id, unit.seed, pos.obs[0], pos.goal,
                                              np.stack([pos.actions, iv.actions]))
        ev = Evaluation(iv, rollout, same, float(q_valid), float(q_invalid), self.threshold, self.mode)
        self._memo[iv.key] = ev
        self.outcomes[ev.outcome] += 1


def evaluate(model: LoadedModel, iv: Intervention, mode: str = "planner", threshold: float | None = None,
             backend: str = "cpu") -> Evaluation:
    """Replay one intervention in this process's simulator and score it: the search property's single step."""
    return Evaluator(model, simulator_replay(backend), mode, threshold).evaluate(iv)


class FalseSuccess(AssertionError):
    """Raised inside the property so Hypothesis shrinks toward the smallest λ that still shows it."""

    def __init__(self, evaluation: Evaluation):
        super().__init__(describe(evaluation))
        self.evaluation = evaluation


@dataclass
class SearchResult:
    """What one search did: the false successes it found (the shrunk one first) and what each call showed."""

    operator: str
    task: str | None
    strategy: str
    budget: int
    sim_calls: int
    outcomes: dict[str, int]
    found: list[Evaluation]
    shrunk: Evaluation | None = None

    @property
    def vacuous(self) -> int:
        return self.outcomes.get(VACUOUS, 0)


def _settings(max_examples: int, seed: int, shrink: bool) -> Callable[[Any], Any]:
    from hypothesis import HealthCheck, Phase, settings
    from hypothesis import seed as hseed

    phases = (Phase.generate, Phase.target, *((Phase.shrink,) if shrink else ()))
    configure = settings(max_examples=max_examples, deadline=None, report_multiple_bugs=False, database=None,
                         phases=phases, suppress_health_check=list(HealthCheck), print_blob=False)
    return lambda fn: hseed(seed)(configure(fn))


def search(model: LoadedModel, aset: AuditSet, operator: str | Operator, *, task: str | None = None,
           split: str = "test", budget: int = 40, shrink_budget: int | None = None, mode: str = "planner",
           threshold: float | None = None, seed: int = 0, fail_fast: bool = True, replay: Replay | None = None,
           progress: bool | None = None) -> SearchResult:
    """Hypothesis search over (base unit, λ) for one operator within `budget` simulator calls.

    `fail_fast` (what a test wants) stops at the first false success and shrinks it within `shrink_budget`
    further calls (default: `budget`); otherwise every false success within the budget is collected.
    """
    from hypothesis import event, given, target

    op = get_operator(operator) if isinstance(operator, str) else operator
    ev_of = Evaluator(model, replay or simulator_replay(aset.sim_backend), mode, threshold)
    limit = budget + ((budget if shrink_budget is None else shrink_budget) if fail_fast else 0)
    found: dict[Any, Evaluation] = {}
    bar = tqdm(total=limit, desc=f"search {task or ''} {op.name}".replace("  ", " "), unit="replay",
               disable=None if progress is None else not progress)

    @_settings(budget, seed, shrink=fail_fast)
    @given(interventions(aset, op, task=task, split=split))
    def prop(iv: Intervention) -> None:
        if ev_of.cached(iv) is None and ev_of.calls >= limit:
            event(BUDGET_SPENT)  # answered as "no failure": shrinking stops here, and the final replay is memoised
            return
        before = ev_of.calls
        ev = ev_of.evaluate(iv)
        bar.update(ev_of.calls - before)
        event(ev.outcome)
        if not ev.verified_failure:
            return
        target(min(ev.violation, 2.0), label="q(a-) - bar")
        if ev.false_success:
            found.setdefault(iv.key, ev)
            if fail_fast:
                raise FalseSuccess(ev)

    shrunk = None
    try:
        prop()
    except FalseSuccess as exc:
        shrunk = exc.evaluation
    finally:
        bar.close()
    first = shrunk.intervention.key if shrunk else None
    ordered = ([shrunk] if shrunk else []) + [e for k, e in found.items() if k != first]
    return SearchResult(op.name, task, "hypothesis", budget, ev_of.calls, dict(ev_of.outcomes), ordered, shrunk)


def random_search(model: LoadedModel, aset: AuditSet, operator: str | Operator, *, task: str | None = None,
                  split: str = "test", budget: int = 40, mode: str = "planner", threshold: float | None = None,
                  seed: int = 0, replay: Replay | None = None) -> SearchResult:
    """The baseline: uniform units and uniform λ on the grid (λ = 0 redrawn), `budget` distinct simulator calls,
    drawn first and then replayed as one batch per task."""
    op = get_operator(operator) if isinstance(operator, str) else operator
    ev_of = Evaluator(model, replay or simulator_replay(aset.sim_backend), mode, threshold)
    units = applicable_units(aset, op, task, split)
    if not units:
        raise AuditError(f"operator {op.name} applies to no {split} unit of {aset.path}")
    rng = np.random.default_rng(seed)
    draws: dict[Any, Intervention] = {}
    for _ in range(budget * 20):
        if len(draws) >= budget:
            break
        params = {p.name: int(rng.integers(p.low, p.high + 1)) for p in op.params}
        if any(params.values()):
            iv = Intervention(units[int(rng.integers(len(units)))], op, params)
            draws.setdefault(iv.key, iv)
    found = {ev.intervention.key: ev for ev in ev_of.evaluate_many(list(draws.values())) if ev.false_success}
    return SearchResult(op.name, task, "random", budget, ev_of.calls, dict(ev_of.outcomes), list(found.values()))


@dataclass(frozen=True)
class SearchJob:
    """One (task, operator) search, described by plain values so any executor can ship it to a worker."""

    spec: str  # model spec, loaded in the worker
    set_path: str
    env_id: str
    operator: str
    split: str = "test"
    budget: int = 40
    mode: str = "planner"
    threshold: float | None = None
    seed: int = 0
    fail_fast: bool = True


_WORKER_STATE: dict[tuple[str, str], tuple[LoadedModel, AuditSet]] = {}


def run_job(job: SearchJob) -> dict[str, Any]:
    """Run one search job (in a worker: the model and set are loaded once per process) and return plain data:
    the outcome counts and each verified false success as a counterexample document."""
    from worldmodel_audit import corpus
    from worldmodel_audit.audit_set import load
    from worldmodel_audit.scoring import load_model

    key = (job.spec, job.set_path)
    if key not in _WORKER_STATE:
        _WORKER_STATE[key] = (load_model(job.spec), load(job.set_path, verify=False))
    model, aset = _WORKER_STATE[key]
    res = search(model, aset, job.operator, task=job.env_id, split=job.split, budget=job.budget, mode=job.mode,
                 threshold=job.threshold, seed=job.seed, fail_fast=job.fail_fast, progress=False)
    return {"env_id": job.env_id, "operator": job.operator, "sim_calls": res.sim_calls, "vacuous": res.vacuous,
            "outcomes": res.outcomes, "described": [describe(e) for e in res.found],
            "counterexamples": [corpus.from_evaluation(e, model, aset).to_json() for e in res.found]}


# ---- the simulator boundary along λ's ray ------------------------------------------------------


@dataclass(frozen=True)
class Boundary:
    """The success/failure boundary on the ray from λ = 0 to a failing λ, each step verified by replay."""

    operator: str
    start: dict[str, int]
    minimal: dict[str, int]  # the smallest failing λ found on the ray
    succeeding: dict[str, int]  # the largest λ below it that still succeeds: the bracket is (succeeding, minimal]
    replays: list[tuple[dict[str, int], bool]]  # every λ replayed, with its simulated success

    @property
    def steps(self) -> int:
        return len(self.replays)


def ray_point(params: dict[str, int], k: int, n: int) -> dict[str, int]:
    """λ·k/n rounded to the grid (k = 0 is the identity, k = n is λ itself)."""
    return {name: round(v * k / n) for name, v in params.items()}


def bisect_boundary(iv: Intervention, replay: Replay) -> Boundary:
    """Bisect λ toward the boundary between simulated success (at λ = 0) and failure (at λ).

    Assumes one crossing on the ray; with several it still returns a verified bracket, just not the first one.
    """
    n = max(abs(v) for v in iv.params.values())
    if n == 0:
        raise AuditError("λ = 0 is the identity: there is no boundary to bisect")
    replays: list[tuple[dict[str, int], bool]] = []

    def succeeds(k: int) -> bool:
        point = ray_point(iv.params, k, n)
        ok = replay(iv.unit.env_id, iv.unit.seed, Intervention(iv.unit, iv.operator, point).actions).succeeded
        replays.append((point, ok))
        return ok

    if succeeds(n):
        raise AuditError(f"{iv.operator.name} {iv.params} succeeds on replay: it is not a failure")
    if not succeeds(0):
        raise AuditError(f"the valid branch of {iv.unit.unit_id} fails on replay: the set and simulator disagree")
    lo, hi = 0, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if succeeds(mid) else (lo, mid)
    return Boundary(iv.operator.name, dict(iv.params), ray_point(iv.params, hi, n), ray_point(iv.params, lo, n),
                    replays)


def describe(ev: Evaluation) -> str:
    """A counterexample in a few lines: unit, shrunk λ, both scores, the simulator's verdict."""
    iv = ev.intervention
    bar = (f"q(a+) = {ev.score_valid:.4f}" if ev.mode == "planner" else f"tau = {ev.threshold:.4f}")
    preds = ", ".join(f"{k}={bool(v[-1])}" for k, v in ev.rollout.predicates.items())
    return (f"{iv.unit.unit_id}: {iv.operator.name} λ = {iv.params} (|λ| = {iv.size:.3f}) scores "
            f"q(a-) = {ev.score_invalid:.4f} >= {bar} ({ev.mode} mode), yet the simulator says "
            f"success = {ev.sim_success} (final step: {preds})")
