"""Verdicts: one intervention replayed from reset(seed) and scored, and what the pair says about the model.

A false success is a verified failure (same start, replay fails) that the model scores at least as high as the
bar: q(a⁺) in planner mode (the planner would pick a⁻), τ_β in threshold mode.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import SEARCH_MODE, SEARCH_MODES
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import SOURCE_ACTIONS, unit_starts
from worldmodel_audit.evaluation.metrics import planner_fooled, shown
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_candidates, start_images
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.sim.replay import Replay, replay_for
from worldmodel_audit.sim.rollout import Rollout, same_start

VACUOUS = "replay still succeeds: not a negative"
UNVERIFIED = "unverified: the replay did not begin at the unit's recorded start (beyond the start tolerance)"
REJECTED = "verified failure, rejected by the model"
FALSE_SUCCESS = "verified false success"
BUDGET_SPENT = "simulator budget spent"

def candidate_actions(iv: Intervention, rollout: Rollout) -> np.ndarray:
    """The intervention's a⁻ in the set's action space: operators edit end-effector plans, and on a converted set
    the replay converts the edit step by step (`rollout.source_actions` is the edit, `rollout.actions` a⁻)."""
    return iv.actions if rollout.source_actions is None else rollout.actions


def fooled(v: float) -> bool:
    """A violation that makes a false success: q(a⁻) at or above its bar (`metrics.planner_fooled`: ties count
    against the model)."""
    return bool(planner_fooled(v, 0.0))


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
    def actions(self) -> np.ndarray:
        """a⁻ as the model scored it: in a converted set's control mode, the replay's conversion of the edit."""
        return candidate_actions(self.intervention, self.rollout)

    @property
    def verified_failure(self) -> bool:
        return self.same_start and not self.sim_success

    @property
    def violation(self) -> float:
        return violation(self.score_invalid, self.score_valid, self.threshold, self.mode)

    @property
    def false_success(self) -> bool:
        return self.verified_failure and fooled(self.violation)

    @property
    def outcome(self) -> str:
        if not self.same_start:
            return UNVERIFIED
        if self.sim_success:
            return VACUOUS
        return FALSE_SUCCESS if self.false_success else REJECTED


class Evaluator:
    """Replays and scores interventions, memoised by (unit, operator, λ), counting simulator calls."""

    def __init__(self, model: LoadedModel, replay: Replay, mode: str = SEARCH_MODE, threshold: float | None = None):
        if mode not in SEARCH_MODES:
            raise AuditError(f"unknown search mode {mode!r}; choose from {', '.join(SEARCH_MODES)}")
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
        same = same_start(rollout, pos.init_state_sha256, pos.goal)
        q_valid, q_invalid = score_candidates(self.model, unit.env_id, unit.seed, pos.obs[0], pos.goal,
                                              np.stack([pos.actions, candidate_actions(iv, rollout)]),
                                              start_images(self.model, pos))
        ev = Evaluation(iv, rollout, same, float(q_valid), float(q_invalid), self.threshold, self.mode)
        self._memo[iv.key] = ev
        self.outcomes[ev.outcome] += 1


def evaluate(model: LoadedModel, iv: Intervention, mode: str = SEARCH_MODE, threshold: float | None = None,
             backend: str = "cpu", control_mode: str | None = None) -> Evaluation:
    """Replay one intervention in this process's simulator and score it: the search property's single step (on a
    set converted to `control_mode`, by default the unit's, the edit is converted as it replays)."""
    pos = iv.unit.positive
    if control_mode is None and SOURCE_ACTIONS in pos.arrays:
        control_mode = str(pos.meta["control_mode"])
    replay = replay_for(unit_starts([iv.unit], backend, control_mode), plans=True)
    return Evaluator(model, replay, mode, threshold).evaluate(iv)


def describe(ev: Evaluation) -> str:
    """A counterexample in a few lines: unit, shrunk λ, both scores, the simulator's verdict."""
    iv = ev.intervention
    ours, theirs = shown(ev.score_invalid, ev.score_valid if ev.mode == "planner" else float(ev.threshold))
    bar = f"q(a+) = {theirs}" if ev.mode == "planner" else f"tau = {theirs}"
    preds = ", ".join(f"{k}={bool(v[-1])}" for k, v in ev.rollout.predicates.items())
    return (f"{iv.unit.unit_id}: {iv.operator.name} λ = {iv.params} (|λ| = {iv.size:.3f}) scores "
            f"q(a-) = {ours} >= {bar} ({ev.mode} mode), yet the simulator says "
            f"success = {ev.sim_success} (final step: {preds})")
