"""Planners attack a model: their contract (bounds, budget, determinism, argmax over what they evaluated), the
attack's verdicts on a planted blind spot with a stand-in simulator, and a real-simulator check of an exploit."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_rollout, requires_sim

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.planning import attack as atk
from worldmodel_audit.planning.plan_shrink import describe_changes, restore, shrink_plan
from worldmodel_audit.planning.planners import CEM, MPPI, Budget, GradientAscent, RandomShooting, get_planner

REF = fmt.load(fmt.REFERENCE_SET)
PLANNERS = [CEM(iterations=3, samples=16, elites=4), MPPI(iterations=3, samples=16, elites=4),
            RandomShooting(samples=16), GradientAscent(particles=4)]
H, A = 50, 4


def counted(objective, gradient=None):
    """A score function counting the candidates it is given; with `gradient`, also the gradient function."""
    calls = []

    def score(candidates: np.ndarray) -> np.ndarray:
        calls.append(len(candidates))
        return objective(candidates)

    def grad(candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(candidates))
        return objective(candidates), gradient(candidates)

    return score, calls, (grad if gradient else None)


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_picks_stay_in_bounds_and_within_the_budget(planner) -> None:
    score, calls, grad = counted(lambda c: c.sum(axis=(1, 2)), np.ones_like)  # rewards ever larger actions
    result = planner.plan(score, np.full((H, A), 0.9, np.float32), 40, np.random.default_rng(0), grad)
    assert result.pick.min() >= -1 and result.pick.max() <= 1
    assert sum(calls) == result.evaluated <= 40


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_the_same_seed_gives_the_same_pick(planner) -> None:
    objective, gradient = (lambda c: -np.abs(c - 0.3).sum(axis=(1, 2))), (lambda c: -np.sign(c - 0.3))
    a = planner.plan(*counted(objective)[:1], np.zeros((H, A), np.float32), 49, np.random.default_rng(7),
                     counted(objective, gradient)[2])
    b = planner.plan(*counted(objective)[:1], np.zeros((H, A), np.float32), 49, np.random.default_rng(7),
                     counted(objective, gradient)[2])
    np.testing.assert_array_equal(a.pick, b.pick)


@pytest.mark.parametrize("planner", PLANNERS, ids=lambda p: p.name)
def test_the_pick_is_the_argmax_of_what_was_evaluated_start_included(planner) -> None:
    start = np.random.default_rng(1).uniform(-1, 1, (H, A)).astype(np.float32)
    seen = []

    def score(candidates: np.ndarray) -> np.ndarray:
        q = -np.square(candidates - start).sum(axis=(1, 2))  # peaks at the start plan
        seen.extend(zip(q, candidates, strict=True))
        return q

    def grad(candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return score(candidates), -2 * (candidates - start)

    result = planner.plan(score, start, 33, np.random.default_rng(0), grad)
    np.testing.assert_array_equal(result.pick, start)
    assert result.score == max(q for q, _ in seen) == 0.0


def test_gradient_ascent_climbs_and_needs_a_gradient() -> None:
    target = np.full((H, A), 0.5, np.float32)
    objective = lambda c: -np.square(c - target).sum(axis=(1, 2))  # noqa: E731
    score, _, grad = counted(objective, lambda c: -2 * (c - target))
    result = GradientAscent(particles=4, lr=0.05).plan(score, np.zeros((H, A), np.float32), 200,
                                                      np.random.default_rng(0), grad)
    assert result.score > objective(np.zeros((1, H, A)))[0] / 10  # most of the way from 0 to the target
    with pytest.raises(AuditError, match="needs a model with action gradients"):
        GradientAscent().plan(score, np.zeros((H, A), np.float32), 10, np.random.default_rng(0))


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


SEGMENT = list(range(20, 25))  # the planted blind spot: the gripper opening while the cube is carried


def segment_fails(actions: np.ndarray) -> bool:
    """The stand-in physics: the cube drops if the gripper opens (≥ 0) on every step of the segment."""
    return bool(np.all(actions[SEGMENT, 3] >= 0))


def test_shrinking_finds_the_planted_minimal_segment() -> None:
    valid = next(u for u in REF.select(task="PickCube-v1")).positive.actions
    pick = np.clip(valid + np.random.default_rng(0).normal(0, 0.3, valid.shape), -1, 1).astype(np.float32)
    pick[SEGMENT, 3] = 1.0  # the planner's pick: noise everywhere, and the gripper opened on the segment

    def preferred(plan: np.ndarray) -> bool:
        return float(plan[SEGMENT, 3].mean()) >= float(valid[SEGMENT, 3].mean())  # blind to everything else

    shrunk = shrink_plan(valid, pick, preferred, segment_fails, budget=64)
    assert shrunk.changed_steps == SEGMENT and shrunk.minimal
    assert segment_fails(shrunk.actions_array()) and preferred(shrunk.actions_array())
    assert shrunk.alpha == pytest.approx(0.5)  # the gripper at -1 + 2α must reach 0: half way
    assert all(not segment_fails(restore(shrunk.actions_array(), valid, [t])) for t in SEGMENT)  # one step less
    assert shrunk.linf == pytest.approx(1.0) and shrunk.sim_calls <= 64
    (line,) = describe_changes(valid, shrunk.actions_array())  # one segment; the pick's noise on it stays
    assert line.startswith("steps 20-24: dx ") and line.endswith("gripper +1.00")


class PlantedSegment:
    """Scores plans by how open the gripper is on the planted segment (and not at all by anything else)."""

    tasks = ("PickCube-v1",)

    def score(self, batch: Batch) -> np.ndarray:
        return 1 / (1 + np.exp(-4 * batch.actions[:, SEGMENT, 3].mean(axis=1)))


def segment_replay(env_id: str, seed: int, actions: np.ndarray):
    unit = next(u for u in REF.select(task=env_id) if u.seed == seed)
    return make_rollout(seed, success=not segment_fails(actions), digest=unit.positive.init_state_sha256,
                        goal=tuple(unit.positive.goal))


def test_the_attack_finds_and_shrinks_the_planted_segment_and_the_corpus_keeps_it(tmp_path) -> None:
    from worldmodel_audit import search
    from worldmodel_audit.store import corpus

    model = LoadedModel(PlantedSegment(), "planted-segment", "planted-segment")
    pick_only = REF.only(["PickCube-v1"])
    config = atk.AttackConfig("warm", budget=129, split="test", shrink=True, shrink_budget=64)
    planner = CEM(iterations=4, samples=32, elites=4, sigma=1.0)
    attempts = atk.attack(model, pick_only, planner, config, replay=segment_replay, cache_dir=tmp_path / "cache")
    exploited = [a for a in attempts if a.exploited]
    assert exploited, [(a.q_pick, a.q_valid, a.sim_success) for a in attempts]
    assert all(a.shrunk["changed_steps"] == SEGMENT and a.shrunk["minimal"] for a in exploited)
    again = atk.attack(model, pick_only, planner, config, replay=None, cache_dir=tmp_path / "cache")
    assert again == attempts  # from the attack cache: no simulator (replay=None would need ManiSkill)
    a = exploited[0]
    cx = corpus.from_attempt(a, pick_only.units[a.unit_id], model, pick_only, planner, config)
    path, written = corpus.save(cx, tmp_path / "corpus")
    assert written and cx.found_by == "planner:cem" and cx.extra["planner"]["samples"] == 32
    back = corpus.read(path)
    back.check_consistent(str(path))
    assert back.actions == a.shrunk["actions"]
    assert back.valid_actions == pick_only.units[a.unit_id].positive.actions.tolist()
    check = search.recheck(back, model, segment_replay)
    assert check.still_false_success  # the regression test a later run makes of it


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
    from worldmodel_audit.sim.replay import replay_for

    model = load_model("reference:rssm-lite-pairwise-rank")
    push = REF.only(["PushCube-v1"])
    attempts = atk.attack(model, push, CEM(iterations=2, samples=32, elites=6), atk.AttackConfig(budget=65))
    replay = replay_for(REF)
    for a in attempts:
        again = replay(a.env_id, a.seed, np.asarray(a.actions, np.float32))
        assert again.succeeded == a.sim_success  # the verdict is a replay from reset(seed), reproducible
    assert any(a.exploited for a in attempts), "CEM warm-started at a+ finds no exploit of the shipped model"


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
def test_a_shrunk_exploit_still_fails_in_the_simulator_while_one_step_less_does_not() -> None:
    from worldmodel_audit.models.scoring import score_candidates
    from worldmodel_audit.models.spec import load_model
    from worldmodel_audit.sim.replay import replay_for

    model = load_model("reference:rssm-lite-pairwise-rank")
    unit = sorted(REF.select(task="PushCube-v1", split="test"), key=lambda u: u.unit_id)[0]
    config = atk.AttackConfig(budget=129, shrink=True, shrink_budget=64)
    (attempt,) = atk.attack(model, REF, CEM(iterations=4, samples=32, elites=6), config, units=[unit])
    assert attempt.exploited and attempt.shrunk and attempt.shrunk["minimal"], attempt.shrunk
    replay, pos = replay_for(REF), unit.positive
    shrunk = np.asarray(attempt.shrunk["actions"], np.float32)
    assert not replay(unit.env_id, unit.seed, shrunk).succeeded  # still a verified failure ...
    q = lambda plans: score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, np.stack(plans))  # noqa: E731
    assert q([shrunk])[0] >= attempt.q_valid  # ... still preferred to a+ ...
    for t in attempt.shrunk["changed_steps"]:  # ... and restoring a+ on any one of its steps breaks one of the two
        less = restore(shrunk, pos.actions, [t])
        assert q([less])[0] < attempt.q_valid or replay(unit.env_id, unit.seed, less).succeeded, t
