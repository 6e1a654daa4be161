"""One API shape: the set is `audit_set` in every facade function (the former names warn), the CLI's settings are
keywords (`wma.attack(model, planner="cem", budget=129)`), and a keyword that contradicts a config is an error.

Cheap: a numpy model, a handful of units, and a replay that stands in for the simulator (the attack's replay is
tested on ManiSkill elsewhere)."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import numpy as np
import pytest
from conftest import make_rollout

import worldmodel_audit as wma
from worldmodel_audit import api
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import writing
from worldmodel_audit.dataset.summary import summarize, summary_json, summary_text
from worldmodel_audit.planning.closed_loop import LoopConfig
from worldmodel_audit.planning.planners import Planner

FACADE = ("audit", "attack", "score", "train_arrays", "mine", "verify", "add_observations", "score_audit_set")
PUSH = "PushCube-v1"


class Preferring:
    """Prefers plans near zero actions: deterministic, no torch."""

    content_hash = "toy-preferring"
    score_kind = "objective"

    def score(self, batch: wma.Batch) -> np.ndarray:
        return -np.abs(batch.actions).mean(axis=(1, 2))


@dataclasses.dataclass
class Spy(Planner):
    """Records its budget and σ, and plans nothing beyond the start."""

    sigma: float = 0.1
    name = "spy"
    seen: list = dataclasses.field(default_factory=list)

    def search(self, score, initial, rng) -> None:
        self.seen.append((score.budget, self.sigma))


@pytest.fixture(scope="module")
def aset() -> wma.AuditSet:
    return wma.load_audit_set()


@pytest.fixture(scope="module")
def units(aset: wma.AuditSet) -> list[wma.ContrastUnit]:
    return sorted(aset.select(split="test", task=PUSH), key=lambda u: u.unit_id)[:2]


def fake_replay(aset: wma.AuditSet):
    """A replay from each unit's recorded start in which every plan fails (no simulator)."""
    def replay(env_id: str, seed: int, actions: np.ndarray):
        pos = next(u.positive for u in aset.units.values() if u.env_id == env_id and u.seed == seed)
        return make_rollout(seed, success=False, digest=pos.init_state_sha256, goal=tuple(pos.goal))
    return replay


def test_every_facade_function_takes_the_set_as_audit_set_and_no_former_name() -> None:
    for name in FACADE:
        params = inspect.signature(getattr(wma, name)).parameters
        assert "audit_set" in params, name
        assert not {"aset", "set_path"} & set(params), name


def test_a_former_set_name_warns_naming_audit_set_and_gives_the_same_result(aset: wma.AuditSet) -> None:
    now = wma.train_arrays(audit_set=aset, tasks=[PUSH])
    with pytest.warns(DeprecationWarning, match=r"train_arrays\(aset=\.\.\.\) is deprecated, use audit_set="):
        before = wma.train_arrays(aset=aset, tasks=[PUSH])
    assert before.keys() == now.keys() and np.array_equal(before[PUSH]["actions"], now[PUSH]["actions"])
    with pytest.warns(DeprecationWarning, match=r"audit\(set_path=\.\.\.\) is deprecated, use audit_set="):
        result = wma.audit(Preferring(), set_path=aset, tasks=[PUSH])
    assert result.aset.env_ids == [PUSH]
    with pytest.raises(wma.AuditError, match="give audit_set= alone"):
        wma.train_arrays(aset, aset=aset)


def test_an_unknown_keyword_is_a_type_error_that_lists_the_accepted_ones() -> None:
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'budgett'; it takes model, audit_set, .*budget"):
        wma.attack(Preferring(), budgett=129)
    with pytest.raises(TypeError, match=r"'bases'.*bases_per_task"):
        wma.mine("reference:rssm-lite-pairwise-rank", "out", bases=2)
    with pytest.raises(TypeError, match=r"verify\(\) got an unexpected keyword argument 'set'; it takes audit_set, "):
        wma.verify(set="x")


def test_attack_takes_the_cli_settings_as_keywords(aset: wma.AuditSet, units: list) -> None:
    attempts = wma.attack(Preferring(), planner="cem", budget=129, units=units, replay=fake_replay(aset))
    assert [a.evaluated for a in attempts] == [129, 129] and {a.planner for a in attempts} == {"cem"}
    spy = Spy()
    wma.attack(Preferring(), aset, spy, start="cold", budget=7, sigma=0.3, units=units[:1], replay=fake_replay(aset))
    assert spy.seen == [(7, 0.3)]
    same = wma.attack(Preferring(), aset, "shooting", wma.AttackConfig(budget=9), budget=9, units=units[:1],
                      replay=fake_replay(aset))  # agreeing with the config is no conflict
    assert same[0].evaluated == 9 and same[0].start == D.START


def test_a_keyword_that_contradicts_a_config_is_an_audit_error(units: list) -> None:
    with pytest.raises(wma.AuditError, match=r"config=AttackConfig\(.*budget=769.*\) and budget=129 disagree"):
        wma.attack(Preferring(), config=wma.AttackConfig(), budget=129, units=units)
    with pytest.raises(wma.AuditError, match=r"bounds=Bounds\(.*\) and max_pfpr=0.5 disagree"):
        wma.audit(Preferring(), bounds=wma.Bounds(max_pfpr=0.2), max_pfpr=0.5)
    with pytest.raises(wma.AuditError, match=r"and replan_every=3 disagree"):
        wma.attack(Preferring(), loop=LoopConfig(5), replan_every=3, units=units)
    with pytest.raises(wma.AuditError, match="give loop='closed'"):
        wma.attack(Preferring(), replan_every=3, units=units)
    with pytest.raises(wma.AuditError, match=r"and planner=\('mppi',\) disagree"):
        wma.mine("reference:rssm-lite-pairwise-rank", "out", wma.MineConfig(planners=("cem",)), planner="mppi")


def test_the_closed_loop_gets_its_settings_from_the_keywords(monkeypatch: pytest.MonkeyPatch, aset: wma.AuditSet,
                                                            units: list) -> None:
    seen = []
    monkeypatch.setattr(api, "closed_loop", lambda model, aset, planner, config, loop, *rest: seen.append(
        (planner.name, config.start, config.budget, loop)) or [])
    wma.attack(Preferring(), aset, planner="cem", start="cold", budget=9, loop="closed", replan_every=25,
               replan_budget=9, units=units)
    assert seen == [("cem", "cold", 9, LoopConfig(25, 9))]


def test_audit_takes_its_bounds_and_beta_as_keywords(aset: wma.AuditSet) -> None:
    result = wma.audit(Preferring(), aset, tasks=[PUSH], max_pfpr=0.5, min_valid_ret=0.25, beta=0.9)
    assert result.bounds == wma.Bounds(0.5, 0.25, D.MAX_INVALID_SELECTION) and result.beta == 0.9


def test_score_takes_a_unit_id_of_the_audit_set(aset: wma.AuditSet, units: list) -> None:
    unit = units[0]
    by_id = wma.score(Preferring(), unit.unit_id, unit.positive.actions, audit_set=aset)
    assert by_id.tolist() == wma.score(Preferring(), unit, unit.positive.actions).tolist()
    with pytest.raises(wma.AuditError, match="has no unit 'nope'"):
        wma.score(Preferring(), "nope", unit.positive.actions, audit_set=aset)
    with pytest.raises(wma.AuditError, match="is not a unit of"):
        wma.score(Preferring(), unit, unit.positive.actions, audit_set=aset.only(["StackCube-v1"]))


def test_mine_takes_the_cli_settings_and_the_former_address(monkeypatch: pytest.MonkeyPatch,
                                                            aset: wma.AuditSet) -> None:
    from worldmodel_audit.engine import labeling

    seen = {}

    class Miner:
        def __init__(self, spec, config, out, workers, executor, address, progress, exclude, audit_set):
            seen.update(config=config, address=address, audit_set=audit_set, workers=workers)

        def run(self) -> str:
            return "mined"

    monkeypatch.setattr(labeling, "Miner", Miner)
    with pytest.warns(DeprecationWarning, match=r"mine\(address=\.\.\.\) is deprecated, use ray_address="):
        done = wma.mine("reference:rssm-lite-pairwise-rank", "out", audit_set=aset, tasks=[PUSH], planner="cem,mppi",
                        start="cold", bases_per_task=2, labels=3, budget=33, workers=2, address="auto")
    assert done == "mined" and seen["address"] == "auto" and seen["audit_set"] is aset and seen["workers"] == 2
    assert seen["config"] == wma.MineConfig((PUSH,), ("cem", "mppi"), ("cold",), bases_per_task=2, labels=3,
                                            budget=33)
    with pytest.raises(wma.AuditError, match="give a spec"):
        wma.mine(Preferring(), "out")


def mined_set(out: Path, outcomes: list[tuple[bool, ...]]) -> Path:
    """A mined set as `wmaudit mine` writes it, without the simulator: per fresh base, its labels' successes."""
    from worldmodel_audit.engine.labeling import unit_items

    items: list = []
    for seed, labels in enumerate(outcomes, start=D.MINE_FIRST_SEED):
        digest, goal = f"{seed:064d}", [0.1, 0.2, 0.3]
        runs = [{"planner": "cem", "start": "warm", "rank": rank, "q": 0.5, "q_valid": 0.4, "success": ok,
                 "init_state_sha256": digest, "goal": goal} for rank, ok in enumerate(labels)]
        arrays = [make_rollout(seed, True, digest, horizon=50)]
        arrays += [make_rollout(seed, ok, digest, horizon=50, value=rank + 1) for rank, ok in enumerate(labels)]
        items += unit_items(PUSH, seed, {"branches": [{"init_state_sha256": digest, "goal": goal, "phases": None},
                                                      *runs]}, [fmt.rollout_arrays(a) for a in arrays], len(items))
    manifest = {"complete": True, "build": {"sim_backend": "cpu"}, "versions": {},
                **summarize([meta for meta, _ in items], [])}
    return writing.write(out, manifest, {PUSH: (writing.trajectory_json(PUSH, {"obs_mode": "state"}, 50, []), items)})


def test_a_mined_sets_summary_says_what_each_count_counts(tmp_path: Path, aset: wma.AuditSet) -> None:
    """2 fresh bases, 3 succeeding labels (a unit each), 3 failing labels (negatives): 5 units, not "5 bases"."""
    mined = fmt.load(mined_set(tmp_path / "mined", [(False, False, True), (False, True, True)]))
    text = summary_text(mined)
    assert "Valid bases" not in text
    assert "Units                            5  2 fresh bases (expert a+) + 3 succeeding labels (a unit each)" in text
    assert "Paired invalid branches          3  failing labels (negatives of their base's unit)" in text
    assert summary_json(mined)["mined"] == {"fresh_bases": 2, "succeeding_labels": 3, "failing_labels": 3}
    assert "mined" not in summary_json(aset) and "Valid bases" in summary_text(aset)  # a built set's, as it was


def test_mining_never_uses_the_audit_sets_val_and_test_units(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from types import SimpleNamespace

    from conftest import synthetic_set

    from worldmodel_audit.engine.labeling import held_out

    own = fmt.load(synthetic_set(tmp_path / "own"))  # Fake-v1 seeds 0, 1, 2: train, val, test
    monkeypatch.setattr(fmt, "load", lambda *args, **kw: SimpleNamespace(units={}))  # the shipped set, as none
    seeds, hashes = held_out([], own)
    assert seeds == {"Fake-v1": {1, 2}} and hashes == {f"{1:064d}", f"{2:064d}"}  # not the train unit's seed 0
    assert held_out([]) == ({}, set())  # without it: the shipped set's val/test units only
