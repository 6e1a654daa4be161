"""The planner-adversarial regime on a stand-in simulator: mined failures become negatives of their a⁺, mined
successes positives, the mined split is stored as an audit set, and nothing of val or test is ever mined."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.engine import mining
from worldmodel_audit.models import train as tr
from worldmodel_audit.planning.attack import Attempt
from worldmodel_audit.sim.rollout import Rollout

REF = fmt.load(fmt.REFERENCE_SET)
PUSH = REF.only(["PushCube-v1"])
VALID = {(u.env_id, u.seed): u.positive for u in REF.units.values()}


def stand_in_replay(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
    """A stand-in simulator: the unit's recorded rollout, succeeding only when the plan is a⁺ to within 0.05."""
    pos = VALID[(env_id, seed)]
    ok = bool(np.max(np.abs(actions - pos.actions)) < 0.05)
    success = np.zeros(len(actions), bool)
    success[-1] = ok
    return Rollout(seed=seed, actions=np.asarray(actions, np.float32), obs=pos.obs.copy(), env_states={},
                   success=success, terminated=success.copy(), truncated=np.zeros(len(actions), bool),
                   predicates={k: np.asarray(v, bool) for k, v in pos.predicates.items()},
                   init_state_sha256=pos.init_state_sha256, goal=pos.goal.copy())


REPLAYS: list[tuple[str, int]] = []
SPLIT_OF = {(u.env_id, u.seed): u.split for u in REF.units.values()}


def counted_replay(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
    REPLAYS.append((env_id, seed))
    return stand_in_replay(env_id, seed, actions)


@pytest.fixture(scope="module")
def mined(tmp_path_factory: pytest.TempPathFactory) -> mining.MiningResult:
    cfg = tr.TrainConfig(model="gru", regime="planner-adversarial", steps=3, hidden=16)
    config = mining.MiningConfig(rounds=2, planners=("shooting",), starts=("warm", "noise"), budget=3)
    return mining.planner_adversarial(PUSH, cfg, config, tmp_path_factory.mktemp("m") / "mined-set",
                                      replay=counted_replay, progress=False)


def test_mined_failures_are_negatives_of_their_valid_plan_and_successes_positives(mined) -> None:
    units = mined.mined_set.select(split="mined")
    assert units and mined.log[0]["attacked"] == 2 * len(PUSH.select(split="train"))
    failures = [u for u in units if u.negatives]
    successes = [u for u in units if not u.negatives]
    assert failures and successes, mined.log
    for u in failures:
        base = VALID[(u.env_id, u.seed)]
        np.testing.assert_array_equal(u.positive.actions, base.actions)  # the pick ranks below its own a⁺
        assert all(not b.success and b.family == "planner" and b.operator == "planner-shooting" for b in u.negatives)
    assert all(u.positive.success for u in successes)
    assert sum(len(u.negatives) for u in failures) == sum(e["failures_mined"] for e in mined.log)
    assert {e["round"] for e in mined.log} == {1, 2} and mined.mined_set.manifest["mined"]["from_split"] == "train"
    train_replays = [r for r in REPLAYS if SPLIT_OF[r] == "train"]
    assert len(train_replays) <= sum(e["attacked"] for e in mined.log)  # a verified pick is stored, not replayed


def test_each_round_is_scored_on_val_only_and_the_best_round_is_kept(mined) -> None:
    assert len(mined.val_by_round) == 3  # round 0 (before mining), then rounds 1 and 2
    scores = [v["score"] for v in mined.val_by_round]
    assert mined.selected_round == scores.index(min(scores))
    for v in mined.val_by_round:
        figures = [v["pfpr"], v["invalid_selection"], *v["exploit_rate"].values()]
        assert v["score"] == pytest.approx(np.mean(figures)) and set(v["exploit_rate"]) == {"shooting"}
    assert {SPLIT_OF[r] for r in REPLAYS} == {"train", "val"}  # the test split is never replayed, let alone mined
    record = mining.trained_record(mined, mining.MiningConfig(rounds=2, planners=("shooting",)))
    assert record["selected_round"] == mined.selected_round
    assert record["mined_set_hash"] == mined.mined_set.content_hash


def test_nothing_from_val_or_test_is_mined_or_trained_on(mined) -> None:
    stored = fmt.load(mined.mined_set.path)  # the stored set, data hashes checked
    assert set(mining.mined_split_sources(stored).values()) == {"train"}
    trained = tr.regime_branches(stored, "planner-adversarial")
    assert {b.split for b in trained} == {"train", "mined"}
    held_out = {(u.env_id, u.seed) for u in stored.units.values() if u.split in ("val", "test")}
    assert not any((b.env_id, b.seed) in held_out for b in trained)
    pairs = tr.pair_indices(trained)
    mined_negatives = sum(b.split == "mined" and b.role == "negative" for b in trained)
    paired = sum(trained[int(j)].split == "mined" for j in pairs[:, 1])
    assert paired == mined_negatives  # every mined failure has a ranking term against its a⁺


def test_only_train_units_can_be_mined() -> None:
    unit = PUSH.select(split="test")[0]
    attempt = Attempt(unit.unit_id, unit.env_id, unit.seed, "cem", "warm", 0.5, 0.9, False, True,
                      unit.positive.actions.tolist(), 0.0, 1)
    with pytest.raises(AuditError, match="only train units are mined"):
        mining.mined_items(PUSH, [attempt], stand_in_replay, 1)


def test_the_stored_mined_split_can_be_audited_and_replayed_like_any_set(mined, tmp_path: Path) -> None:
    from conftest import wmaudit

    res = wmaudit("show", "--set", str(mined.mined_set.path), "--json")
    assert res.returncode == 0 and '"mined"' in res.stdout


def test_the_engine_rounds_never_mine_their_own_sets_val_or_test_units(tmp_path: Path, monkeypatch) -> None:
    """`engine_rounds` hands its set to the miner, so the set's val/test seeds and starts are held out beside the
    shipped set's (its train units may be mined from)."""
    from conftest import synthetic_set

    from worldmodel_audit.engine import dagger, labeling

    aset = fmt.load(synthetic_set(tmp_path / "set", env_id="PushCube-v1"))  # train, val, test: seeds 0, 1, 2
    shipped = synthetic_set(tmp_path / "shipped", units=1, env_id="PushCube-v1")  # its one unit: train
    monkeypatch.setattr(fmt, "REFERENCE_SET", shipped)  # a small stand-in for the shipped set (quick to load)
    held: dict[str, set] = {}

    class Stop(Exception):
        pass

    class Recorder(labeling.Miner):
        def run(self) -> labeling.Mined:  # what this run would hold out, and no mining
            seeds, held["hashes"] = labeling.held_out(self.exclude, self.audit_set)
            held["seeds"] = seeds["PushCube-v1"]
            raise Stop

    monkeypatch.setattr(dagger, "Miner", Recorder)
    out = tmp_path / "engine"
    out.mkdir()
    (out / "round0.safetensors").write_bytes(b"")  # round 0 done: the next call mines round 1
    (out / "round0.val.json").write_text('{"score": 0.0}')
    cfg = dagger.EngineConfig(schedule=(1,), planners=("cem",), starts=("warm",))
    with pytest.raises(Stop):
        dagger.engine_rounds(aset, tr.TrainConfig(model="gru"), cfg, out, progress=False)
    start = {u.split: u.positive.init_state_sha256 for u in aset.units.values()}
    assert {start["val"], start["test"]} <= held["hashes"] and start["train"] not in held["hashes"]
    assert {1, 2} <= held["seeds"]
