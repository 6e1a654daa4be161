"""Searching operator parameters λ for new simulator-verified false successes, with Hypothesis.

The property: draw a base unit and λ, build a⁻ = T_k(a⁺, λ), replay it from reset(seed) exactly as admission
does, and — if the replay fails from the same start — score it. A false success is q(a⁻) ≥ q(a⁺) (planner
mode: the planner would pick a⁻) or q(a⁻) ≥ τ_β (threshold mode). Replays that still succeed are not negatives;
they are counted, not assumed away. Hypothesis `target`s the violation and shrinks λ toward 0.

Each example costs one simulator call (repeats are memoised), so the example budget is the call budget;
shrinking gets a budget of its own. One simulator env serves every example of a process.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, event, given, settings, target
from hypothesis import seed as hseed

from worldmodel_audit.core.defaults import SEARCH_BUDGET, SEARCH_MODE, SEARCH_MODES, SPLIT
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.spec import ModelSpec, load_model
from worldmodel_audit.search.intervention import Intervention, applicable_units, skipped_units
from worldmodel_audit.search.outcome import BUDGET_SPENT, UNVERIFIED, VACUOUS, Evaluation, Evaluator, describe
from worldmodel_audit.search.strategies import interventions
from worldmodel_audit.sim.replay import Replay, replay_for
from worldmodel_audit.store import corpus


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
    skipped: dict[str, str] = field(default_factory=dict)  # unit id -> why no operator edits it (no EE plan)

    @property
    def vacuous(self) -> int:
        return self.outcomes.get(VACUOUS, 0)

    @property
    def unverified(self) -> int:
        """Replays that did not begin at their unit's recorded start: neither failures nor successes."""
        return self.outcomes.get(UNVERIFIED, 0)


@dataclass(frozen=True)
class SearchConfig:
    """One (operator, task) search: what is searched, within which simulator budget, judged how.

    Plain values only, so any executor can ship it to a worker.
    """

    operator: str
    task: str | None = None
    split: str = SPLIT
    budget: int = SEARCH_BUDGET
    shrink_budget: int | None = None  # further calls for shrinking the first find (default: `budget`)
    mode: str = SEARCH_MODE
    threshold: float | None = None  # τ_β, for threshold mode
    seed: int = 0  # the Hypothesis seed (random search: the rng seed)
    fail_fast: bool = True  # stop at the first false success and shrink it; else collect all within the budget

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise AuditError("the search budget must be at least 1 simulator call")
        if self.mode not in SEARCH_MODES:
            raise AuditError(f"unknown search mode {self.mode!r}; choose from {', '.join(SEARCH_MODES)}")
        check_seed(self.seed)

    @property
    def call_limit(self) -> int:
        """Simulator calls at most: the budget, plus the shrink budget when the first find is shrunk."""
        shrink = self.budget if self.shrink_budget is None else self.shrink_budget
        return self.budget + (shrink if self.fail_fast else 0)


# Registered for users who run the search under a profile of their own making (`--hypothesis-profile=wmaudit-ci`).
settings.register_profile("wmaudit-ci", deadline=None, database=None, suppress_health_check=list(HealthCheck),
                          print_blob=False, report_multiple_bugs=False)


def search_settings(max_examples: int, shrink: bool) -> settings:
    """The loaded Hypothesis profile's settings, with what the search owns set here: the example budget (one
    simulator call each), the phases, no deadline (a replay takes ~0.2 s), no example database (the corpus is
    ours, and runs stay reproducible for a seed) and no health checks on the slow property."""
    phases = (Phase.generate, Phase.target, *((Phase.shrink,) if shrink else ()))
    return settings(settings.default, max_examples=max_examples, deadline=None, report_multiple_bugs=False,
                    database=None, phases=phases, suppress_health_check=list(HealthCheck))


def _settings(max_examples: int, seed: int, shrink: bool) -> Callable[[Any], Any]:
    configure = search_settings(max_examples, shrink)
    return lambda fn: hseed(seed)(configure(fn))


def _evaluator(model: LoadedModel, aset: AuditSet, config: SearchConfig, replay: Replay | None) -> Evaluator:
    return Evaluator(model, replay or replay_for(aset, plans=True), config.mode, config.threshold)


def search(model: LoadedModel, aset: AuditSet, config: SearchConfig, *, replay: Replay | None = None,
           progress: bool | None = None) -> SearchResult:
    """Hypothesis search over (base unit, λ) for one operator within `config.budget` simulator calls.

    `fail_fast` (what a test wants) stops at the first false success and shrinks it within `shrink_budget`
    further calls; otherwise every false success within the budget is collected.
    """
    op = get_operator(config.operator)
    ev_of = _evaluator(model, aset, config, replay)
    limit = config.call_limit
    found: dict[Any, Evaluation] = {}
    bar = progress_bar(total=limit, desc=f"search {config.task or ''} {op.name}".replace("  ", " "), unit="replay",
                       enabled=progress)

    @_settings(config.budget, config.seed, shrink=config.fail_fast)
    @given(interventions(aset, op, task=config.task, split=config.split))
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
            if config.fail_fast:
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
    return SearchResult(op.name, config.task, "hypothesis", config.budget, ev_of.calls, dict(ev_of.outcomes),
                        ordered, shrunk, skipped_units(aset, op, config.task, config.split))


def random_search(model: LoadedModel, aset: AuditSet, config: SearchConfig, *,
                  replay: Replay | None = None) -> SearchResult:
    """The baseline: uniform units and uniform λ on the grid (λ = 0 redrawn), `budget` distinct simulator calls,
    drawn first and then replayed as one batch per task."""
    op = get_operator(config.operator)
    ev_of = _evaluator(model, aset, config, replay)
    units = applicable_units(aset, op, config.task, config.split)
    if not units:
        raise AuditError(f"operator {op.name} applies to no {config.split} unit of {aset.path}")
    rng = np.random.default_rng(config.seed)
    draws: dict[Any, Intervention] = {}
    for _ in range(config.budget * 20):
        if len(draws) >= config.budget:
            break
        params = {p.name: int(rng.integers(p.low, p.high + 1)) for p in op.params}
        if any(params.values()):
            iv = Intervention(units[int(rng.integers(len(units)))], op, params)
            draws.setdefault(iv.key, iv)
    found = {ev.intervention.key: ev for ev in ev_of.evaluate_many(list(draws.values())) if ev.false_success}
    return SearchResult(op.name, config.task, "random", config.budget, ev_of.calls, dict(ev_of.outcomes),
                        list(found.values()), skipped=skipped_units(aset, op, config.task, config.split))


_WORKER_STATE: dict[tuple[ModelSpec | str, str], tuple[LoadedModel, AuditSet]] = {}


def run_job(job: tuple[ModelSpec | str, str, SearchConfig]) -> dict[str, Any]:
    """Run one (model, set path, config) search in a worker (the model and set are loaded once per process);
    returns plain data: the outcome counts and each verified false success as a counterexample document."""
    spec, set_path, config = job
    if (spec, set_path) not in _WORKER_STATE:
        model = spec.load() if isinstance(spec, ModelSpec) else load_model(spec)
        _WORKER_STATE[(spec, set_path)] = (model, load(set_path))
    model, aset = _WORKER_STATE[(spec, set_path)]
    res = search(model, aset, config, progress=False)
    return {"env_id": config.task, "operator": config.operator, "sim_calls": res.sim_calls, "vacuous": res.vacuous,
            "unverified": res.unverified,
            "outcomes": res.outcomes, "described": [describe(e) for e in res.found], "skipped": res.skipped,
            "counterexamples": [corpus.from_evaluation(e, model, aset).to_json() for e in res.found]}
