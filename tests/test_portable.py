"""Another machine, on any machine: reset(seed) is made to land a few ulps off the recorded start (as it does on
another CPU family: `sim.nudge`), and every verdict must stay the same; a start beyond the tolerance, an edit with
every hash recomputed, and a real label flip must still be caught."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import requires_sim

from worldmodel_audit.core.defaults import START_ATOL, TRAJECTORY_ATOL
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import writing
from worldmodel_audit.sim import start as st
from worldmodel_audit.sim.nudge import nudged_resets

pytestmark = [requires_sim, pytest.mark.sim]
REF = fmt.load(fmt.REFERENCE_SET)


def test_a_reset_a_few_ulps_off_reaches_the_recorded_start() -> None:
    from worldmodel_audit.sim.pool import simulator_for

    unit = sorted(REF.select(task="PushCube-v1", split="test"), key=lambda u: u.unit_id)[0]
    b, start = unit.positive, REF.recorded_start(unit.env_id, unit.seed)
    sim = simulator_for(unit.env_id)
    here = sim.replay(b.seed, b.actions, start)
    with nudged_resets():
        unrestored = sim.replay(b.seed, b.actions)  # no recorded start given: the nudged reset as it is
        there = sim.replay(b.seed, b.actions, start)
    assert unrestored.init_state_sha256 != b.init_state_sha256  # the injection moves the start
    assert there.start == st.RESTORED and 0 < there.start_delta <= START_ATOL
    assert there.init_state_sha256 == b.init_state_sha256 and np.array_equal(there.goal, b.goal)
    np.testing.assert_array_equal(there.obs[0], b.obs[0])  # the model scores the very start it would have
    # the restored start replays bitwise as this machine's own reset (bitwise: two runs on one machine)
    assert fmt.data_sha256(fmt.rollout_arrays(there)) == fmt.data_sha256(fmt.rollout_arrays(here))
    assert there.succeeded == b.success


def test_a_start_beyond_the_tolerance_is_never_restored() -> None:
    from worldmodel_audit.sim.pool import simulator_for
    from worldmodel_audit.sim.rollout import same_start

    unit = sorted(REF.select(task="PushCube-v1", split="test"), key=lambda u: u.unit_id)[0]
    with nudged_resets(offset=1e-3):
        r = simulator_for(unit.env_id).replay(unit.seed, unit.positive.actions,
                                              REF.recorded_start(unit.env_id, unit.seed))
    assert r.start == st.DIFFERS and r.start_delta > START_ATOL
    assert not same_start(r, unit.positive.init_state_sha256, unit.positive.goal)


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    """One PushCube base, built here with one fragility draw."""
    from worldmodel_audit.dataset.build import BuildConfig, build

    out = tmp_path_factory.mktemp("portable") / "set"
    build(BuildConfig(tasks=("PushCube-v1",), bases_per_task=1, random_failures_per_task=1, fragility_draws=1), out,
          progress=False)
    return fmt.load(out)


def rewritten(aset: fmt.AuditSet, out: Path, edit) -> fmt.AuditSet:
    """The set written again with `edit(meta, arrays)` applied to every branch, every hash recomputed."""
    tasks = {}
    for env_id in aset.env_ids:
        doc = json.loads((aset.path / aset.manifest["files"][env_id]["json"]).read_text())
        doc.pop("episodes", None)
        items = []
        for b in aset.branches:
            if b.env_id == env_id:
                meta, arrays = dict(b.meta), {k: v.copy() for k, v in b.arrays.items()}
                edit(meta, arrays)
                items.append((meta, arrays))
        tasks[env_id] = (doc, items)
    manifest = {k: v for k, v in aset.manifest.items() if k not in ("files", "content_hash", "schema")}
    return fmt.load(writing.write(out, manifest, tasks), stamp_cache=None)


def test_verify_holds_on_another_machine(small: fmt.AuditSet) -> None:
    from worldmodel_audit.dataset.verify import verify

    with nudged_resets():
        result = verify(small, fragility_draws=1)
    assert result.ok, result.problems + result.fragile
    assert result.starts[st.RESTORED] == result.total == len(small.branches)
    assert result.label_agree == result.total and 0 < result.max_start_delta <= START_ATOL


def _edit_obs_within_tolerance(meta: dict, arrays: dict) -> None:
    arrays["obs"][5:] += np.float32(TRAJECTORY_ATOL / 100)  # a trajectory another machine could give


def test_a_trajectory_within_the_tolerance_passes_and_is_reported(small: fmt.AuditSet, tmp_path: Path) -> None:
    from worldmodel_audit.dataset.verify import verify

    result = verify(rewritten(small, tmp_path / "drift", _edit_obs_within_tolerance), fragility_draws=0)
    assert result.ok and result.bitwise == 0 and result.within_tolerance == result.total
    assert all(v >= TRAJECTORY_ATOL / 100 * 0.99 for v in result.slices["PushCube-v1"].values())


def _flip_a_negative(meta: dict, arrays: dict) -> None:
    if meta["role"] == "negative":
        meta["success"] = True


def _move_the_goal(meta: dict, arrays: dict) -> None:
    meta["goal"] = [meta["goal"][0] + 0.05, *meta["goal"][1:]]


def _edit_obs0(meta: dict, arrays: dict) -> None:
    arrays["obs"][0, -3:] += np.float32(0.05)


def _edit_the_start_hash(meta: dict, arrays: dict) -> None:
    meta["init_state_sha256"] = "0" * 64


def _move_the_start(meta: dict, arrays: dict) -> None:
    for key in arrays:
        if key.startswith("env_states/actors/cube"):
            arrays[key][0, 0] += np.float32(0.01)  # 1 cm: far beyond the start tolerance


def _swap_the_split(meta: dict, arrays: dict) -> None:
    if meta["role"] != "random_failure":
        meta["split"] = "test" if meta["split"] != "test" else "train"


@pytest.mark.parametrize(("edit", "check"), [(_flip_a_negative, "label"), (_move_the_goal, "goal"),
                                             (_edit_obs0, "obs0"), (_edit_the_start_hash, "start"),
                                             (_move_the_start, "start"), (_swap_the_split, "split")])
def test_an_edit_with_every_hash_recomputed_fails_verify_on_another_machine(
        small: fmt.AuditSet, tmp_path: Path, edit, check: str) -> None:
    from worldmodel_audit.dataset.verify import verify

    edited = rewritten(small, tmp_path / "edited", edit)
    with nudged_resets():
        result = verify(edited, fragility_draws=0)
    assert not result.ok and check in {p["check"] for p in result.problems}, result.problems


def test_the_attack_gives_the_same_verdicts_on_another_machine() -> None:
    from worldmodel_audit.models.spec import load_model
    from worldmodel_audit.planning import attack as atk
    from worldmodel_audit.planning.planners import CEM

    model = load_model("reference:rssm-lite-pairwise-rank")
    push = REF.only(["PushCube-v1"])
    planner, config = CEM(iterations=2, samples=32, elites=6), atk.AttackConfig(budget=65)
    here = atk.attack(model, push, planner, config)
    with nudged_resets():
        there = atk.attack(model, push, planner, config)
    with nudged_resets(offset=1e-3):
        elsewhere = atk.attack(model, push, planner, config, units=[push.units[a.unit_id] for a in here[:2]])
    assert any(a.exploited for a in here), "CEM warm-started at a+ finds no exploit of the shipped model"
    assert [a.exploited for a in there] == [a.exploited for a in here]
    assert [a.sim_success for a in there] == [a.sim_success for a in here]
    assert atk.summarize(there)["metrics"]["unverified"] == 0
    m = atk.summarize(elsewhere)["metrics"]
    assert m["unverified"] == 2 and not any(a.exploited for a in elsewhere)
    assert {a.outcome for a in elsewhere} == {atk.UNVERIFIED}
    assert "unverified" in atk.gate_problem(m, 1.0)  # the gate fails on them, even with a bound of 1
