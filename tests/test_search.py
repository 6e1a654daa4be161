"""The Hypothesis search: strategies, the property, shrinking, the boundary bisection and the corpus."""

from __future__ import annotations

import functools
import json
import multiprocessing
from pathlib import Path

import numpy as np
import pytest
import toy_models
from conftest import make_rollout, requires_sim
from hypothesis import find

from worldmodel_audit import search
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.search import strategies as wst
from worldmodel_audit.store import corpus

REF = fmt.load(fmt.REFERENCE_SET, verify=False)


@functools.cache
def planted() -> LoadedModel:
    return LoadedModel(toy_models.PlantedGripperBlindSpot(), "planted", "toy-planted")


@functools.cache
def oracle() -> LoadedModel:
    return LoadedModel(toy_models.LabelOracle(), "oracle", "toy-oracle")


def fake_replay(fails_from: int, param: str = "open_steps"):
    """A stand-in simulator: the branch fails once λ[param] reaches `fails_from` (from the valid start)."""

    def replay(env_id: str, seed: int, actions: np.ndarray):
        unit = next(u for u in REF.select(task=env_id) if u.seed == seed)
        changed = int(np.sum(actions[:, 3] != unit.positive.actions[:, 3]))
        rollout = make_rollout(seed, success=changed < fails_from, digest=unit.positive.init_state_sha256,
                               goal=tuple(unit.positive.goal))
        return rollout

    return replay


# ---- strategies --------------------------------------------------------------------------------


def test_parameter_strategies_stay_on_the_grid_and_shrink_toward_the_identity() -> None:
    assert find(wst.operator_params("open-lift"), lambda lam: lam["open_steps"] >= 7) == {"open_steps": 7}
    assert find(wst.operator_params("wrong-direction-push"), lambda lam: abs(lam["angle_deg"]) >= 30) == {
        "angle_deg": 30}
    assert find(wst.operator_params("grasp-offset"), lambda lam: lam["dy_mm"] <= -40) == {"dx_mm": 0, "dy_mm": -40}
    assert find(wst.operator_params("open-lift", nonzero=True), lambda lam: True) == {"open_steps": 1}
    with pytest.raises(Exception):  # noqa: B017 - Hypothesis raises NoSuchExample: nothing outside the bounds
        find(wst.operator_params("open-lift"), lambda lam: lam["open_steps"] > 50)


def test_base_units_filter_by_task_split_family_and_operator() -> None:
    pick_test = wst.applicable_units(REF, "open-lift", task="PickCube-v1", split="test")
    assert pick_test and all(u.env_id == "PickCube-v1" and u.split == "test" for u in pick_test)
    assert {u.env_id for u in wst.applicable_units(REF, "open-lift")} == {"PickCube-v1", "StackCube-v1"}
    release = wst.applicable_units(REF, family="release_support", split="val")
    assert release and all("release_support" in u.families for u in release)
    assert find(wst.base_units(REF, split="test"), lambda u: True).unit_id == min(
        u.unit_id for u in REF.select(split="test"))
    with pytest.raises(AuditError, match="no units"):
        wst.base_units(REF, task="PushCube-v1", operator="open-lift")


def test_intervention_applies_the_operator_to_the_stored_plan() -> None:
    unit = wst.applicable_units(REF, "open-lift", split="test")[0]
    iv = wst.Intervention(unit, get_operator("open-lift"), {"open_steps": 50})
    stored = next(b for b in unit.negatives if b.operator == "open-lift" and b.params == {"open_steps": 50})
    np.testing.assert_array_equal(iv.actions, stored.actions)  # the build's negative, rebuilt from the plan
    assert len(repr(iv)) < 100


# ---- the search property, with a stand-in simulator ----------------------------------------------


def test_search_finds_the_planted_blind_spot_and_shrinks_to_its_edge() -> None:
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=30),
                        replay=fake_replay(10))
    assert res.shrunk is not None and res.shrunk.false_success
    assert res.shrunk.intervention.params == {"open_steps": toy_models.PlantedGripperBlindSpot.EDGE}
    assert res.sim_calls <= 60
    assert res.found[0] is res.shrunk


def test_search_counts_still_successful_candidates_instead_of_assuming_them_away() -> None:
    res = search.search(oracle(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=25),
                        replay=fake_replay(30))
    assert res.found == [] and res.shrunk is None
    assert res.sim_calls == 25
    assert res.vacuous > 0 and res.outcomes[search.REJECTED] > 0
    assert sum(res.outcomes.values()) == res.sim_calls


def test_units_without_an_end_effector_plan_are_skipped_with_their_reason(tmp_path: Path) -> None:
    from worldmodel_audit.dataset.extend import extend

    pick = REF.only(["PickCube-v1"])
    base = pick.select(split="test")[0].positive  # a planner's pick kept as a positive: no phases, no source plan
    mined = {**base.meta, "unit_id": f"{base.unit_id}-mined-r1-cem-warm", "split": fmt.MINED_SPLIT, "phases": None}
    arrays = {k: v for k, v in base.arrays.items() if k != fmt.SOURCE_ACTIONS}
    aset = fmt.load(extend(pick, {"PickCube-v1": [(mined, arrays)]}, tmp_path / "set"), verify=False)
    config = search.SearchConfig("open-lift", task="PickCube-v1", split=None, budget=3, shrink_budget=0)
    res = search.search(oracle(), aset, config, replay=fake_replay(30))
    assert res.sim_calls == 3 and list(res.skipped) == [mined["unit_id"]]
    assert "no phase annotations" in res.skipped[mined["unit_id"]]
    assert mined["unit_id"] not in {u.unit_id for u in wst.applicable_units(aset, "open-lift")}
    assert search.random_search(oracle(), aset, config, replay=fake_replay(30)).skipped == res.skipped
    assert search.search(oracle(), aset, search.SearchConfig("open-lift", task="PickCube-v1", budget=3),
                         replay=fake_replay(30)).skipped == {}  # the test split: every unit has its plan


def test_threshold_mode_compares_with_tau() -> None:
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=30,
                                                            mode="threshold", threshold=0.995),
                        replay=fake_replay(10))
    assert res.found == []  # 0.99 < tau
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=30,
                                                            mode="threshold", threshold=0.9),
                        replay=fake_replay(10))
    assert res.shrunk is not None and res.shrunk.violation == pytest.approx(0.09)
    with pytest.raises(AuditError, match="threshold"):
        search.Evaluator(planted(), fake_replay(10), mode="threshold")


def test_collect_mode_spends_the_budget_and_random_search_is_the_baseline() -> None:
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=20,
                                                            fail_fast=False),
                        replay=fake_replay(10))
    assert res.shrunk is None and res.sim_calls <= 20 and res.found
    assert all(e.false_success for e in res.found)
    rnd = search.random_search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=20),
                               replay=fake_replay(10))
    assert rnd.sim_calls == 20 and rnd.strategy == "random"
    again = search.random_search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=20),
                                 replay=fake_replay(10))
    assert [e.intervention.key for e in rnd.found] == [e.intervention.key for e in again.found]


class _BatchReplay:
    """`fake_replay` with a `many` method, as the GPU simulator's replays have: records each batch's size."""

    def __init__(self, fails_from: int):
        self.single, self.batches = fake_replay(fails_from), []

    def __call__(self, env_id: str, seed: int, actions: np.ndarray):
        return self.single(env_id, seed, actions)

    def many(self, env_id: str, seeds: list[int], actions: list[np.ndarray]):
        self.batches.append(len(seeds))
        return [self.single(env_id, s, a) for s, a in zip(seeds, actions, strict=True)]


def test_random_search_replays_its_draws_as_one_batch() -> None:
    batched = _BatchReplay(10)
    rnd = search.random_search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=20),
                               replay=batched)
    one_by_one = search.random_search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=20),
                                      replay=fake_replay(10))
    assert batched.batches == [20] and rnd.sim_calls == 20
    assert [e.intervention.key for e in rnd.found] == [e.intervention.key for e in one_by_one.found]
    assert rnd.outcomes == one_by_one.outcomes


def test_bisection_finds_the_boundary_with_a_verified_bracket() -> None:
    unit = wst.applicable_units(REF, "open-lift", task="PickCube-v1", split="test")[0]
    iv = wst.Intervention(unit, get_operator("open-lift"), {"open_steps": 50})
    b = search.bisect_boundary(iv, fake_replay(17))
    assert b.minimal == {"open_steps": 17} and b.succeeding == {"open_steps": 16}
    assert b.steps <= 2 + 6
    with pytest.raises(AuditError, match="not a failure"):
        search.bisect_boundary(wst.Intervention(unit, iv.operator, {"open_steps": 5}), fake_replay(17))


# ---- the corpus ------------------------------------------------------------------------------------


def _counterexample(open_steps: int = 20) -> corpus.Counterexample:
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=30),
                        replay=fake_replay(10))
    ev = res.shrunk
    if open_steps != ev.intervention.params["open_steps"]:
        iv = wst.Intervention(ev.intervention.unit, ev.intervention.operator, {"open_steps": open_steps})
        ev = search.Evaluator(planted(), fake_replay(10)).evaluate(iv)
    return corpus.from_evaluation(ev, planted(), REF)


def test_corpus_round_trip_dedup_and_clear_errors(tmp_path: Path) -> None:
    cx = _counterexample()
    path, written = corpus.save(cx, tmp_path)
    assert written and corpus.save(cx, tmp_path) == (path, False)
    doc = json.loads(path.read_text())
    for key in ("env_id", "seed", "unit_id", "operator", "family", "params", "actions", "score_valid",
                "score_invalid", "threshold", "sim_success", "model", "versions"):
        assert key in doc
    assert doc["sim_success"] is False and doc["model"]["content_hash"] == "toy-planted"
    assert "hypothesis" in doc["versions"] and "mani_skill" in doc["versions"]
    assert corpus.load(tmp_path) == [cx]
    iv = search.intervention_of(cx)
    np.testing.assert_array_equal(iv.actions, cx.actions_array())
    path.write_text(path.read_text()[:200])
    with pytest.raises(AuditError, match="corrupted or truncated"):
        corpus.load(tmp_path)
    path.write_text(json.dumps({"format": corpus.FORMAT, "env_id": "x"}))
    with pytest.raises(AuditError, match="missing fields"):
        corpus.load(tmp_path)


def test_counterexamples_record_their_physics_and_merge_only_into_a_set_of_the_same(tmp_path: Path) -> None:
    cx = _counterexample()
    assert cx.sim_backend == REF.sim_backend == "cpu"
    older = {k: v for k, v in cx.to_json().items() if k != "sim_backend"}  # written before the field existed
    assert corpus.Counterexample.from_json(older).sim_backend == "cpu"
    corpus.save(corpus.Counterexample(**{**cx.to_json(), "sim_backend": "gpu"}), tmp_path / "gpu")
    with pytest.raises(AuditError, match=r"verified on gpu physics, but .* labelled on cpu physics"):
        corpus.merge(tmp_path / "gpu", REF.path, out=tmp_path / "merged", replay=fake_replay(10))
    assert not (tmp_path / "merged").exists()


def _write_many(root: str, start: int, count: int) -> None:
    base = _counterexample()
    for i in reversed(range(start, start + count)):  # each smaller than the last: every save replaces
        corpus.save(corpus.Counterexample(**{**base.to_json(), "params": {"open_steps": i}}), root)


def test_concurrent_writers_keep_the_smallest_and_tear_nothing(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_write_many, args=(str(tmp_path), start, 30)) for start in (1, 20)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    saved = corpus.load(tmp_path)
    assert [cx.params["open_steps"] for cx in saved] == [1]  # one file for the unit and operator: the smallest
    assert not list(tmp_path.glob(".*.tmp"))


def test_one_file_per_unit_and_operator_keeps_the_smallest(tmp_path: Path) -> None:
    base = _counterexample(20)
    path, written = corpus.save(base, tmp_path)
    assert written and path.name == f"{base.unit_id}-open-lift.json"
    larger = corpus.Counterexample(**{**base.to_json(), "params": {"open_steps": 30}})
    assert corpus.save(larger, tmp_path) == (path, False)
    assert corpus.save(base, tmp_path) == (path, False)  # the same one again
    smaller = corpus.Counterexample(**{**base.to_json(), "params": {"open_steps": 12}})
    assert corpus.save(smaller, tmp_path) == (path, True)
    assert corpus.load(tmp_path) == [smaller] and smaller.size < base.size < larger.size
    planner = corpus.Counterexample(**{**base.to_json(), "operator": "planner-cem", "family": corpus.PLANNER_FAMILY,
                                       "params": {}})
    nearer = corpus.Counterexample(**{**planner.to_json(), "actions": (
        (planner.actions_array() + planner.valid_actions_array()) / 2).tolist()})
    assert corpus.save(planner, tmp_path)[1] and corpus.save(nearer, tmp_path)[1]  # nearer to a+: smaller
    assert not corpus.save(planner, tmp_path)[1]
    assert sorted(p.name for p in tmp_path.glob("*.json")) == sorted([path.name, f"{base.unit_id}-planner-cem.json"])


# ---- with the simulator ------------------------------------------------------------------------------


@requires_sim
@pytest.mark.sim
def test_real_search_verifies_the_planted_counterexample_and_replays_it(tmp_path: Path) -> None:
    res = search.search(planted(), REF, search.SearchConfig("open-lift", task="PickCube-v1", budget=12,
                                                            shrink_budget=16))
    assert res.shrunk is not None
    ev = res.shrunk
    assert ev.verified_failure and not ev.rollout.succeeded and ev.same_start
    edge = toy_models.PlantedGripperBlindSpot.EDGE
    lam = ev.intervention.params["open_steps"]
    assert lam >= edge
    if lam > edge:  # shrunk to the region's edge: one step less is not a verified failure
        below = wst.Intervention(ev.intervention.unit, ev.intervention.operator, {"open_steps": lam - 1})
        assert search.replay_for(REF)(below.unit.env_id, below.unit.seed, below.actions).succeeded
    cx = corpus.from_evaluation(ev, planted(), REF)
    corpus.save(cx, tmp_path)
    [saved] = corpus.load(tmp_path)
    assert saved.start_state == REF.recorded_start(saved.env_id, saved.seed).to_json()  # it carries its start
    again = search.recheck(saved, planted(), search.replay_for(saved))
    assert again.still_false_success and not again.sim_success and again.same_start
    fixed = search.recheck(saved, oracle(), search.replay_for(saved))
    assert not fixed.still_false_success


def test_the_search_honours_the_loaded_hypothesis_profile_but_owns_its_budget() -> None:
    from hypothesis import Verbosity, settings

    from worldmodel_audit.search.operator_search import search_settings

    settings.register_profile("wmaudit-test-verbose", verbosity=Verbosity.verbose, max_examples=1000, deadline=5)
    previous = settings.default
    settings.load_profile("wmaudit-test-verbose")
    try:
        s = search_settings(max_examples=7, shrink=False)
    finally:
        settings.load_profile("default")
    assert s.verbosity == Verbosity.verbose  # the profile's choice
    assert s.max_examples == 7 and s.deadline is None and s.database is None  # the search's own
    assert previous is not None and settings.get_profile("wmaudit-ci").deadline is None


def test_gathering_corpora_keeps_the_smallest_of_each(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from worldmodel_audit.cli import main

    base = _counterexample(20)
    for folder, steps in (("a", 20), ("b", 14), ("c", 31)):
        corpus.save(corpus.Counterexample(**{**base.to_json(), "params": {"open_steps": steps}}), tmp_path / folder)
    assert main(["corpus", "gather", *(str(tmp_path / f) for f in "abc"), "--into", str(tmp_path / "all")]) == 0
    assert [cx.params["open_steps"] for cx in corpus.load_all(tmp_path / "all")] == [14]  # in its model's folder
    assert "gathered 3 counterexample(s) from 3 folder(s): wrote 2" in capsys.readouterr().out
