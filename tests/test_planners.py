"""Planners attack a model: their contract (bounds, budget, determinism, argmax over what they evaluated), the
attack's verdicts on a planted blind spot with a stand-in simulator, and a real-simulator check of an exploit."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_rollout, requires_sim

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.errors import AuditError
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.search import attack as atk
from worldmodel_audit.search.planners import CEM, MPPI, Budget, RandomShooting, get_planner

REF = fmt.load(fmt.REFERENCE_SET)
PLANNERS = [CEM(iterations=3, samples=16, elites=4), MPPI(iterations=3, samples=16, elites=4),
            RandomShooting(samples=16)]
H, A = 50, 4


def counted(objective):
    calls = []

    def score(candidates: np.ndarray) -> np.ndarray:
        calls.append(len(candidates))
        return objective(candidates)

    return score, calls


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_picks_stay_in_bounds_and_within_the_budget(planner) -> None:
    score, calls = counted(lambda c: c.sum(axis=(1, 2)))  # rewards ever larger actions
    result = planner.plan(score, np.full((H, A), 0.9, np.float32), 40, np.random.default_rng(0))
    assert result.pick.min() >= -1 and result.pick.max() <= 1
    assert sum(calls) == result.evaluated <= 40


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_the_same_seed_gives_the_same_pick(planner) -> None:
    objective = lambda c: -np.abs(c - 0.3).sum(axis=(1, 2))  # noqa: E731
    a = planner.plan(counted(objective)[0], np.zeros((H, A), np.float32), 49, np.random.default_rng(7))
    b = planner.plan(counted(objective)[0], np.zeros((H, A), np.float32), 49, np.random.default_rng(7))
    np.testing.assert_array_equal(a.pick, b.pick)


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_the_pick_is_the_argmax_of_what_was_evaluated_start_included(planner) -> None:
    start = np.random.default_rng(1).uniform(-1, 1, (H, A)).astype(np.float32)
    seen = []

    def score(candidates: np.ndarray) -> np.ndarray:
        q = -np.square(candidates - start).sum(axis=(1, 2))  # peaks at the start plan
        seen.extend(zip(q, candidates, strict=True))
        return q

    result = planner.plan(score, start, 33, np.random.default_rng(0))
    np.testing.assert_array_equal(result.pick, start)
    assert result.score == max(q for q, _ in seen) == 0.0


def test_a_budget_refuses_past_its_end() -> None:
    budget = Budget(lambda c: np.zeros(len(c)), 3)
    assert len(budget(np.zeros((5, H, A)))) == 3 and budget.left == 0 and len(budget(np.zeros((1, H, A)))) == 0
    with pytest.raises(AuditError):
        Budget(lambda c: c, 0)


class OpenGripperBlindSpot:
    """Scores a plan by how much it opens the gripper: the planted exploit (an open gripper never lifts a cube)."""

    tasks = None

    def score(self, batch: Batch) -> np.ndarray:
        return 1 / (1 + np.exp(-batch.actions[:, :, 3].mean(axis=1) * 4))


def fake_replay(env_id: str, seed: int, actions: np.ndarray):
    """A stand-in simulator: the plan fails once the gripper closes on 3 steps fewer than the valid plan does."""
    unit = next(u for u in REF.select(task=env_id) if u.seed == seed)
    closed, needed = int(np.sum(actions[:, 3] < 0)), int(np.sum(unit.positive.actions[:, 3] < 0)) - 2
    return make_rollout(seed, success=closed >= needed, digest=unit.positive.init_state_sha256,
                        goal=tuple(unit.positive.goal))


def test_the_attack_finds_the_planted_blind_spot() -> None:
    model = LoadedModel(OpenGripperBlindSpot(), "blind", "blind")
    pick_only = REF.only(["PickCube-v1"])
    attempts = atk.attack(model, pick_only, CEM(iterations=4, samples=32, elites=6, sigma=0.5),
                          atk.AttackConfig("warm", budget=129), replay=fake_replay)
    assert attempts and all(a.exploited for a in attempts)
    assert all(a.q_pick >= a.q_valid and not a.sim_success for a in attempts)
    report = atk.summarize(attempts)
    assert report["metrics"]["exploit_rate"]["value"] == 1.0
    lo, hi = report["metrics"]["exploit_rate"]["ci95"]
    assert lo < 1.0 and hi == pytest.approx(1.0)
    assert set(report["starts"][0]) >= {"unit_id", "env_id", "seed", "planner", "start", "q_valid", "q_pick",
                                         "sim_success", "exploited", "actions"}


def test_a_model_that_prefers_the_valid_plan_is_not_exploited() -> None:
    valid = {(b.env_id, b.seed): b.actions for b in REF.branches if b.role == "positive"}

    class Faithful:
        def score(self, batch: Batch) -> np.ndarray:
            v = np.stack([valid[(batch.env_id, int(s))] for s in batch.seeds])
            return -np.abs(batch.actions - v).sum(axis=(1, 2))

    model = LoadedModel(Faithful(), "faithful", "faithful")
    model.model.score_kind = "objective"
    attempts = atk.attack(model, REF.only(["PickCube-v1"]), RandomShooting(samples=16), atk.AttackConfig(budget=33),
                          replay=fake_replay)
    assert not any(a.exploited for a in attempts) and all(a.sim_success for a in attempts)


def test_wilson_intervals_and_unknown_names() -> None:
    assert atk.wilson(0, 0) == (0.0, 1.0)
    lo, hi = atk.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    with pytest.raises(AuditError, match="unknown planner 'nope'"):
        get_planner("nope")
    with pytest.raises(AuditError, match="unknown start"):
        atk.AttackConfig("lukewarm")
    assert get_planner("cem", sigma=0.03).sigma == 0.03


@requires_sim
@pytest.mark.sim
def test_a_reported_exploit_replays_as_a_failure_in_the_simulator() -> None:
    from worldmodel_audit.models.spec import load_model
    from worldmodel_audit.sim.replay import simulator_replay

    model = load_model("reference:rssm-lite-pairwise-rank")
    push = REF.only(["PushCube-v1"])
    attempts = atk.attack(model, push, CEM(iterations=2, samples=32, elites=6), atk.AttackConfig(budget=65))
    replay = simulator_replay()
    for a in attempts:
        again = replay(a.env_id, a.seed, np.asarray(a.actions, np.float32))
        assert again.succeeded == a.sim_success  # the verdict is a replay from reset(seed), reproducible
    assert any(a.exploited for a in attempts), "CEM warm-started at a+ finds no exploit of the shipped model"
