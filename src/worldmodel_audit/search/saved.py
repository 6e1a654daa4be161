"""A saved counterexample as the λ search sees it: replayed and re-scored by the model under test (`recheck`: is it
still a false success, by the outcome's rule?), or turned back into an `Intervention` (`intervention_of`: what
`wmaudit shrink` edits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.format import Branch, ContrastUnit
from worldmodel_audit.evaluation.metrics import shown
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.scoring import Images, score_candidates
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.search.outcome import fooled, violation
from worldmodel_audit.sim.rollout import same_start
from worldmodel_audit.store.counterexample import Counterexample
from worldmodel_audit.store.starts import start_images_of


@dataclass(frozen=True)
class Recheck:
    """A saved counterexample replayed and re-scored by the model under test."""

    counterexample: Counterexample
    sim_success: bool
    same_start: bool
    score_valid: float
    score_invalid: float
    threshold: float | None

    @property
    def violation(self) -> float:
        return violation(self.score_invalid, self.score_valid, self.threshold, self.counterexample.mode)

    @property
    def still_false_success(self) -> bool:
        return not self.sim_success and self.same_start and fooled(self.violation)

    def comparison(self) -> str:
        """The scores as the verdict compares them, every digit shown that decides it: `q(a-) = 0.9900 >= q(a+) =
        0.5000` (a tie counts against the model)."""
        cx = self.counterexample
        name, bar = ("q(a+)", self.score_valid) if cx.mode == "planner" else ("tau", self.threshold)
        bar = float(bar if bar is not None else math.nan)
        ours, theirs = shown(self.score_invalid, bar)
        sign = ">=" if fooled(self.violation) else "<"
        return f"q(a-) = {ours} {sign} {name} = {theirs}" + (" (a tie: it counts against the model)" * (
            self.score_invalid == bar))


def recheck(cx: Counterexample, model: Any, replay: Any, threshold: float | None = None,
            images: Images | None = None) -> Recheck:
    """Replay a⁻ from its recorded start (is it still a verified failure?) and score a⁺ and a⁻ with `model` from the
    observation and goal of the start that replay reached; an image model sees the start's camera `images`
    (default: read from the set the counterexample was found on)."""
    if images is None:
        images = start_images_of(cx, model)
    rollout = replay(cx.env_id, cx.seed, cx.actions_array())
    same = same_start(rollout, cx.init_state_sha256, cx.goal)
    # the start's observation as this replay reached it, not the stored obs0 (a file's obs0 is not evidence)
    q = score_candidates(model, cx.env_id, cx.seed, rollout.obs[0], rollout.goal,
                         np.stack([cx.valid_actions_array(), cx.actions_array()]), images)
    return Recheck(cx, rollout.succeeded, same, float(q[0]), float(q[1]),
                   threshold if threshold is not None else cx.threshold)


def intervention_of(cx: Counterexample) -> Intervention:
    """The counterexample as an `Intervention` on a stand-in unit built from its own fields."""
    meta = {"episode_id": -1, "unit_id": cx.unit_id, "role": "positive", "operator": None, "family": None,
            "params": {}, "split": "found", "episode_seed": cx.seed, "success": True, "goal": list(cx.goal),
            "init_state_sha256": cx.init_state_sha256, "phases": cx.phases,
            **({"control_mode": cx.control_mode} if cx.control_mode else {})}
    obs0 = np.asarray(cx.obs0, np.float32)[None]
    source = {fmt.SOURCE_ACTIONS: cx.plans()[0]} if cx.control_mode else {}  # what the operator edits
    start = {f"env_states/{k}": np.asarray(v, np.float32)[None] for k, v in (cx.start_state or {}).items()}
    positive = Branch(cx.env_id, meta, {"actions": cx.valid_actions_array(), "obs": obs0, **source, **start})
    unit = ContrastUnit(cx.unit_id, cx.env_id, cx.seed, "found", positive, ())
    return Intervention(unit, get_operator(cx.operator), dict(cx.params))
