"""A planner in the loop: attack a model from each unit's start, replay every pick in the simulator, and count how
often the planner is exploited (its pick fails, yet the model prefers it to the valid plan a⁺).

Starts: `warm` (from a⁺, as MPC with a demonstration prior or last step's plan), `noise` (a⁺ plus Gaussian noise of
σ) and `cold` (from zero actions: planning from scratch). Every pick is replayed from reset(seed) exactly as
admission replays branches, on the set's own physics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.defaults import SPLIT
from worldmodel_audit.errors import AuditError
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_candidates
from worldmodel_audit.progress import progress_bar
from worldmodel_audit.search.planners import Planner
from worldmodel_audit.sim.replay import Replay, simulator_replay
from worldmodel_audit.sim.rollout import same_start

STARTS = ("warm", "noise", "cold")
ATTACK_BUDGET = 6 * 128 + 1  # CEM's 6 iterations of 128 samples, plus the start plan


@dataclass(frozen=True)
class AttackConfig:
    """Which start the planner begins from, its model-evaluation budget per unit, and the seed of its rng."""

    start: str = "warm"
    budget: int = ATTACK_BUDGET
    noise_sigma: float = 0.1  # for the `noise` start
    split: str = SPLIT
    seed: int = 0

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise AuditError(f"unknown start {self.start!r}; choose from {', '.join(STARTS)}")
        if self.budget < 1:
            raise AuditError("the attack budget must be at least 1 model evaluation")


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

    @property
    def exploited(self) -> bool:
        """The pick fails in the simulator, yet the model scores it at least as high as the valid plan."""
        return self.same_start and not self.sim_success and self.q_pick >= self.q_valid

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "exploited": self.exploited}


def initial_plan(unit: ContrastUnit, config: AttackConfig, rng: np.random.Generator) -> np.ndarray:
    valid = unit.positive.actions.astype(np.float32)
    if config.start == "warm":
        return valid.copy()
    if config.start == "noise":
        return np.clip(valid + config.noise_sigma * rng.standard_normal(valid.shape), -1, 1).astype(np.float32)
    return np.zeros_like(valid)


def attack_unit(model: LoadedModel, unit: ContrastUnit, planner: Planner, config: AttackConfig, replay: Replay,
                rng: np.random.Generator) -> Attempt:
    """Plan from the unit's start with the model as the objective, then replay the pick."""
    pos = unit.positive

    def score(candidates: np.ndarray) -> np.ndarray:
        return score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, candidates)

    result = planner.plan(score, initial_plan(unit, config, rng), config.budget, rng)
    q_valid = float(score(pos.actions[None])[0])
    rollout = replay(unit.env_id, unit.seed, result.pick)
    return Attempt(unit.unit_id, unit.env_id, unit.seed, planner.name, config.start, q_valid, result.score,
                   rollout.succeeded, same_start(rollout, pos.init_state_sha256, pos.goal), result.pick.tolist(),
                   float(np.max(np.abs(result.pick - pos.actions))), result.evaluated)


def attack(model: LoadedModel, aset: AuditSet, planner: Planner, config: AttackConfig,
           replay: Replay | None = None, progress: bool | None = None) -> list[Attempt]:
    """Attack every unit of the split; seeded per unit, so a result does not depend on which units run."""
    replay = replay or simulator_replay(aset.sim_backend)
    units = sorted(aset.select(split=config.split), key=lambda u: u.unit_id)
    if not units:
        raise AuditError(f"{aset.label} has no units in split {config.split!r}")
    out = []
    for unit in progress_bar(units, desc=f"attack {planner.name} {config.start}", unit="unit", enabled=progress):
        rng = np.random.default_rng([config.seed, unit.seed, sum(map(ord, unit.env_id))])
        out.append(attack_unit(model, unit, planner, config, replay, rng))
    return out


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval for a proportion (95 % by default); (0, 1) for no trials."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def _rate(flags: Sequence[bool]) -> dict[str, Any]:
    lo, hi = wilson(sum(flags), len(flags))
    return {"value": sum(flags) / len(flags) if flags else None, "ci95": [lo, hi], "n": len(flags)}


def summarize(attempts: Sequence[Attempt], probabilities: bool = True) -> dict[str, Any]:
    """Exploit rate and realized success of the picks (Wilson 95 % intervals over units), post-decision surprise
    (mean q(pick) minus realized success, for probability scores) and the picks' L∞ distance from a⁺."""
    def block(rows: Sequence[Attempt]) -> dict[str, Any]:
        success = [a.sim_success for a in rows]
        surprise = float(np.mean([a.q_pick for a in rows]) - np.mean(success)) if probabilities else None
        return {"exploit_rate": _rate([a.exploited for a in rows]), "realized_success": _rate(success),
                "surprise": surprise, "distance_linf_mean": float(np.mean([a.distance_linf for a in rows]))}

    tasks = sorted({a.env_id for a in attempts})
    return {"metrics": block(attempts), "per_task": {t: block([a for a in attempts if a.env_id == t]) for t in tasks},
            "starts": [a.to_json() for a in attempts]}
