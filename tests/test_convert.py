"""Converting sets to other control modes: real replays of a few units per task in the target mode, the converted
set's record, ManiSkill's replay tool on a converted file, and what the rest of the library does with it."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import requires_sim, wmaudit
from replay_tool import run_replay_tool

from worldmodel_audit.core.defaults import TRAJECTORY_ATOL
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import writing
from worldmodel_audit.dataset.completeness import PLAN_KEYS
from worldmodel_audit.dataset.convert import convert
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.sim.pool import simulator_for

pytestmark = [requires_sim, pytest.mark.sim]
pytest_plugins = ["pytester"]
SPLITS = ("train", "val", "test")


def reference_subset(out: Path, tasks: tuple[str, ...] | None = None, splits: tuple[str, ...] = SPLITS) -> Path:
    """The shipped set cut to the unit with the fewest negatives of each task and split (no random failures), with
    its start images."""
    ref = fmt.load(fmt.REFERENCE_SET)
    keep = set()
    for env_id in tasks or ref.env_ids:
        for split in splits:
            units = sorted(ref.select(split=split, task=env_id), key=lambda u: (len(u.negatives), u.unit_id))
            keep.add(units[0].unit_id)
    docs = {}
    for env_id in tasks or ref.env_ids:
        doc = json.loads((ref.path / f"{env_id}.json").read_text())
        doc.pop("episodes")
        branches = [b for b in ref.branches if b.env_id == env_id and b.unit_id in keep and b.role != "random_failure"]
        docs[env_id] = (doc, [({**b.meta, "episode_id": i}, b.arrays) for i, b in enumerate(branches)])
    manifest = {k: v for k, v in ref.manifest.items() if k not in ("files", "content_hash", "schema", "excluded")}
    # a subset's splits are not what the split rule gives its own bases, nor its units what the build plan makes:
    # it records no split fractions and no plan
    manifest["build"] = {k: v for k, v in manifest["build"].items() if k not in ("split_fractions", *PLAN_KEYS)}
    manifest.update(summarize([m for _, items in docs.values() for m, _ in items], []))
    return writing.write(out, manifest, docs, observations_from=ref.path)  # its start images too


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    """One val and one test unit per task: what an audit needs (the threshold comes from val)."""
    return fmt.load(reference_subset(tmp_path_factory.mktemp("source") / "set", splits=("val", "test")))


@pytest.fixture(scope="module")
def joint_pos(source: fmt.AuditSet, tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    out, _ = convert(source, "pd_joint_pos", tmp_path_factory.mktemp("converted") / "joint-pos")
    return fmt.load(out)


def state_arrays(arrays) -> dict:
    """A trajectory's arrays but its actions (which a conversion changes)."""
    return {k: v for k, v in arrays.items() if k not in ("actions", fmt.SOURCE_ACTIONS)}


def test_every_branch_converted_to_joint_targets_replays_bitwise_with_its_label(source: fmt.AuditSet,
                                                                                joint_pos: fmt.AuditSet) -> None:
    record = joint_pos.manifest["conversion"]
    assert record["control_mode"] == "pd_joint_pos" and joint_pos.control_mode == "pd_joint_pos"
    assert record["branches"]["kept"] == record["branches"]["replayed"] == len(source.branches)
    # the source was recorded on another machine: its trajectories agree within the tolerance, not in bytes
    assert record["branches"]["within_tolerance"] == len(source.branches)
    assert [u.unit_id for u in joint_pos.units.values()] == [u.unit_id for u in source.units.values()]
    for unit in joint_pos.units.values():
        assert unit.split == source.units[unit.unit_id].split
    by_episode = {(b.env_id, b.episode_id): b for b in source.branches}
    for env_id in joint_pos.env_ids:
        sim, ee = simulator_for(env_id, control_mode="pd_joint_pos"), simulator_for(env_id)
        for b in [b for b in joint_pos.branches if b.env_id == env_id][:3]:
            original = by_episode[(env_id, b.meta["source_episode_id"])]
            start = joint_pos.recorded_start(env_id, b.seed)
            assert b.actions.shape == (50, 8) and b.meta["control_mode"] == "pd_joint_pos"
            rollout = sim.replay(b.seed, b.actions, start)
            assert rollout.succeeded == b.success
            assert rollout.init_state_sha256 == b.init_state_sha256 == original.init_state_sha256
            np.testing.assert_array_equal(rollout.obs, b.obs)  # converted and replayed here: bitwise
            np.testing.assert_array_equal(b.plan_actions, original.actions)
            # the joint targets drive the arm exactly as the end-effector plan does, here: bitwise, one machine
            here = fmt.rollout_arrays(ee.replay(original.seed, original.actions, start))
            assert fmt.data_sha256(state_arrays(here)) == fmt.data_sha256(state_arrays(b.arrays))


def test_the_converted_set_verifies_in_its_own_control_mode_and_shows_its_table(push_joint: fmt.AuditSet) -> None:
    # the module's smallest converted set (its every branch replayed 1 + 3 times): `verify` is what it checks
    res = wmaudit("verify", "--set", str(push_joint.path), "--json")
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout)
    assert report["branches"] == len(push_joint.branches) and report["sim_backend"] == "cpu"
    assert report["ok"] and report["label_agreement"] == 1.0 and report["data_agreement"] == 1.0  # converted here
    assert report["fragility_draws"] == 3 and report["fragile"] == [] and report["split_rule"] == "not recorded"
    shown = wmaudit("show", "--set", str(push_joint.path))
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "control mode pd_joint_pos (converted from" in shown.stdout and "Valid bases" in shown.stdout


@pytest.fixture(scope="module")
def push_train(tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    """PushCube's train unit with the fewest negatives (seed 2): its positive still succeeds in the other modes."""
    return fmt.load(reference_subset(tmp_path_factory.mktemp("push-train") / "small", tasks=("PushCube-v1",),
                                     splits=("train",)))


@pytest.mark.parametrize("mode", ["pd_joint_delta_pos", "pd_ee_delta_pose"])
def test_other_modes_keep_only_branches_whose_label_and_start_hold_in_them(mode: str, push_train: fmt.AuditSet,
                                                                           tmp_path: Path) -> None:
    small = push_train
    out, conv = convert(small, mode, tmp_path / mode)
    converted = fmt.load(out)
    sim = simulator_for("PushCube-v1", control_mode=mode)
    assert [x.tolist() for x in converted.action_bounds("PushCube-v1")] == [x.tolist() for x in sim.action_bounds()]
    for b in converted.branches:
        rollout = sim.replay(b.seed, b.actions, converted.recorded_start(b.env_id, b.seed))
        assert rollout.succeeded == b.success and rollout.init_state_sha256 == b.init_state_sha256
    record = converted.manifest["conversion"]
    dropped = record["branches"]["replayed"] - record["branches"]["kept"]
    reasons = [x["reason"] for x in converted.manifest["excluded"] if x["reason"].startswith("B_convert")]
    assert (dropped == 0) == (not reasons) and record["branches"]["kept"] == len(converted.branches)
    assert [u.unit_id for u in converted.units.values()] == ["PushCube-v1-seed0002"]
    assert conv.fraction(conv.kept) == record["branches"]["kept"] / record["branches"]["replayed"]
    if mode == "pd_ee_delta_pose":  # zero rotation, the same position delta: the same drive targets
        assert converted.branches[0].actions.shape == (50, 7)
        assert record["branches"]["within_tolerance"] == record["branches"]["kept"] == len(small.branches)
        np.testing.assert_array_equal(converted.branches[0].actions[:, 3:6], 0)


def test_manifest_records_the_conversion_and_unit_ids_and_splits_hold(source: fmt.AuditSet,
                                                                      joint_pos: fmt.AuditSet) -> None:
    record = joint_pos.manifest["conversion"]
    assert record["source"]["content_hash"] == source.content_hash
    assert set(record["per_family"]) == {"positive", *(b.family for b in source.branches if b.family)}
    assert all(row["label_agreement"] == 1.0 for row in record["per_family"].values())
    low, high = joint_pos.action_bounds("PickCube-v1")
    assert low.shape == high.shape == (8,) and joint_pos.action_names("PickCube-v1")[0] == "q1"
    doc = json.loads((joint_pos.path / "PickCube-v1.json").read_text())
    assert doc["env_info"]["env_kwargs"]["control_mode"] == "pd_joint_pos"
    assert {e["control_mode"] for e in doc["episodes"]} == {"pd_joint_pos"}
    assert joint_pos.manifest["splits"] == source.manifest["splits"]


def test_maniskill_replay_tool_reads_a_converted_task_file(joint_pos: fmt.AuditSet, tmp_path: Path) -> None:
    res = run_replay_tool(joint_pos.path, "PickCube-v1", tmp_path, 3)
    assert res.returncode == 0, res.stderr[-2000:]
    episodes = json.loads((tmp_path / "PickCube-v1.json").read_text())["episodes"][:3]
    with h5py.File(tmp_path / "PickCube-v1.state.pd_joint_pos.physx_cpu.h5") as replayed, \
            h5py.File(tmp_path / "PickCube-v1.h5") as stored:
        for i, ep in enumerate(episodes):
            assert bool(replayed[f"traj_{i}/success"][-1]) == ep["success"], ep["unit_id"]
            np.testing.assert_array_equal(replayed[f"traj_{i}/actions"][()], stored[f"traj_{i}/actions"][()])
            # the tool sets the whole first env state (the robot's root pose too, which moves it by ~1e-8 on some
            # CPUs): the cube's trajectory agrees within the tolerance
            np.testing.assert_allclose(replayed[f"traj_{i}/env_states/actors/cube"][:, :7],
                                       stored[f"traj_{ep['episode_id']}/env_states/actors/cube"][:, :7],
                                       rtol=0, atol=TRAJECTORY_ATOL, err_msg=ep["unit_id"])


def test_bad_conversions_are_one_line_and_write_nothing(joint_pos: fmt.AuditSet, tmp_path: Path) -> None:
    again = wmaudit("convert", "--set", str(joint_pos.path), "--control-mode", "pd_joint_delta_pos", "--out",
                    str(tmp_path / "twice"))
    assert again.returncode == 2 and "already converted" in again.stderr and len(again.stderr.splitlines()) == 1
    unknown = wmaudit("convert", "--control-mode", "pd_ee_pose", "--out", str(tmp_path / "x"))
    assert unknown.returncode == 2 and "invalid choice" in unknown.stderr
    keep = tmp_path / "mine"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    refused = wmaudit("convert", "--control-mode", "pd_joint_pos", "--out", str(keep))
    assert refused.returncode == 2 and (keep / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "twice").exists() and not (tmp_path / "x").exists()
    with pytest.raises(AuditError, match="unknown control mode"):
        convert(fmt.load(fmt.REFERENCE_SET), "pd_base_vel", tmp_path / "y")


JOINT_MODEL = '''
import numpy as np

class JointTargets:
    """A stand-in for a model trained on pd_joint_pos actions: it prefers plans that keep the gripper open."""

    control_mode = "pd_joint_pos"
    content_hash = "toy-joint-targets"

    def score(self, batch):
        assert batch.actions.shape[1:] == (50, 8), batch.actions.shape
        return 1.0 / (1.0 + np.exp(-batch.actions[:, :, -1].mean(1)))

def make():
    return JointTargets()
'''


@pytest.fixture(scope="module")
def joint_model(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("models") / "joint_model.py"
    path.write_text(JOINT_MODEL)
    return f"{path}:make"


def test_the_reference_models_are_refused_on_a_converted_set(joint_pos: fmt.AuditSet) -> None:
    res = wmaudit("audit", "--world-model", "reference:rssm-lite-pairwise-rank", "--set", str(joint_pos.path))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "takes pd_ee_delta_pos actions" in res.stderr and "pd_joint_pos" in res.stderr
    sharded = wmaudit("attack", "--world-model", "reference:rssm-lite-pairwise-rank", "--set", str(joint_pos.path),
                      "--workers", "2", "--no-cache")  # refused before any worker starts, in one line
    assert sharded.returncode == 2 and len(sharded.stderr.strip().splitlines()) == 1, sharded.stderr
    assert "takes pd_ee_delta_pos actions" in sharded.stderr
    from worldmodel_audit.models.spec import load_model

    model = load_model("reference:rssm-lite-success-only")
    with pytest.raises(AuditError, match="takes pd_ee_delta_pos actions"):
        from worldmodel_audit.evaluation import audit

        audit.run(model, joint_pos.path)


def test_a_model_in_the_sets_mode_is_audited_by_the_cli_and_the_plugin(joint_pos: fmt.AuditSet, joint_model: str,
                                                                       pytester: pytest.Pytester) -> None:
    res = wmaudit("audit", "--world-model", joint_model, "--set", str(joint_pos.path), "--no-cache")
    assert res.returncode in (0, 1), res.stderr[-2000:]
    assert "pFPR@95ValTPR" in res.stdout and "3 units" in res.stdout
    result = pytester.runpytest_subprocess(f"--world-model={joint_model}", f"--audit-set={joint_pos.path}",
                                           "--audit-report-only", "-p", "no:cacheprovider")
    assert result.ret == 0, result.stdout.str()[-3000:]
    assert result.parseoutcomes().get("passed", 0) + result.parseoutcomes().get("xfailed", 0) >= 3


def test_render_replays_a_converted_unit_in_its_mode(joint_pos: fmt.AuditSet, tmp_path: Path) -> None:
    unit = next(iter(joint_pos.units.values()))
    out = tmp_path / "unit.png"
    res = wmaudit("render", unit.unit_id, "--set", str(joint_pos.path), "--branch", unit.negatives[0].operator,
                  "--out", str(out), "--width", "96")
    assert res.returncode == 0, res.stderr[-2000:]
    assert out.stat().st_size > 0


def test_replay_of_a_converted_unit_agrees_with_its_labels(joint_pos: fmt.AuditSet) -> None:
    unit = next(iter(joint_pos.units.values()))
    res = wmaudit("replay", unit.unit_id, "--set", str(joint_pos.path), "--branch", unit.negatives[0].operator)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "agrees" in res.stdout and "start: as recorded" in res.stdout


class Tie:
    """Scores every pd_joint_pos plan alike: any verified failure ties a⁺, so the search finds one at once."""

    control_mode = "pd_joint_pos"

    def score(self, batch) -> np.ndarray:
        assert batch.actions.shape[-1] == 8
        return np.full(len(batch), 0.5)


class GripperOpen(Tie):
    """Prefers plans whose gripper is open on average: a planner opens it, and the cube drops."""

    def score(self, batch) -> np.ndarray:
        assert batch.actions.shape[-1] == 8
        return 1.0 / (1.0 + np.exp(-batch.actions[:, :, -1].mean(1)))


def test_operators_edit_the_end_effector_plan_and_the_search_converts_each_edit(joint_pos: fmt.AuditSet,
                                                                               tmp_path: Path) -> None:
    from worldmodel_audit import search
    from worldmodel_audit.models.protocol import LoadedModel
    from worldmodel_audit.search.intervention import Intervention, unit_plan
    from worldmodel_audit.sim.replay import replay_for
    from worldmodel_audit.store import corpus

    model = LoadedModel(Tie(), "tie", None)
    res = search.search(model, joint_pos, search.SearchConfig("open-lift", task="PickCube-v1", budget=3,
                                                              shrink_budget=0), progress=False)
    assert res.found, res.outcomes
    ev = res.found[0]
    unit = ev.intervention.unit
    np.testing.assert_array_equal(unit_plan(unit).actions, unit.positive.plan_actions)
    assert unit.positive.plan_actions.shape == (50, 4) and unit.positive.actions.shape == (50, 8)
    edit = Intervention(unit, ev.intervention.operator, ev.intervention.params).actions
    np.testing.assert_array_equal(ev.rollout.source_actions, edit)
    assert ev.actions.shape == (50, 8) and not ev.sim_success
    cx = corpus.from_evaluation(ev, model, joint_pos)
    assert cx.control_mode == "pd_joint_pos" and np.asarray(cx.actions).shape == (50, 8)
    cx.check_consistent("the counterexample")
    check = search.recheck(cx, model, replay_for(cx))
    assert check.still_false_success  # the stored joint targets fail on a plain replay in their mode too
    corpus.save(cx, tmp_path / "corpus")
    merged, added = corpus.merge(tmp_path / "corpus", joint_pos.path, tmp_path / "merged")
    [found] = fmt.load(merged).select(split="found")
    assert added == 1 and fmt.load(merged).control_mode == "pd_joint_pos"
    np.testing.assert_array_equal(found.positive.plan_actions, unit.positive.plan_actions)
    np.testing.assert_array_equal(found.negatives[0].actions, ev.actions)


def test_planners_act_in_the_sets_action_space_within_its_bounds(joint_pos: fmt.AuditSet) -> None:
    from worldmodel_audit.models.protocol import LoadedModel
    from worldmodel_audit.planning.attack import AttackConfig, attack
    from worldmodel_audit.planning.planners import CEM

    unit = joint_pos.select(split="test", task="PickCube-v1")[0]
    low, high = joint_pos.action_bounds(unit.env_id)
    assert (low < -1).any() and (high > 1).any()  # joint limits, not [-1, 1]
    model = LoadedModel(GripperOpen(), "gripper-open", None)
    for start in ("warm", "cold"):
        [attempt] = attack(model, joint_pos, CEM(iterations=2, samples=8, elites=2), AttackConfig(start, budget=17),
                           units=[unit])
        pick = attempt.pick()
        assert pick.shape == (50, 8) and (pick >= low).all() and (pick <= high).all()
        assert attempt.same_start and attempt.evaluated == 17



def test_the_html_report_of_a_converted_set_says_its_control_mode(joint_pos: fmt.AuditSet, joint_model: str) -> None:
    from worldmodel_audit.evaluation import audit
    from worldmodel_audit.present import report

    result = audit.run(joint_model, joint_pos.path)
    page = report.html_report(result, render=True, worst=1, progress=False)  # one filmstrip, replayed in its mode
    source_hash = joint_pos.manifest["conversion"]["source"]["content_hash"][:16]
    assert f'id="control-mode">pd_joint_pos (converted from {source_hash})' in page
    assert 'id="fig-worst-0"' in page and "data:image/png;base64," in page


@pytest.fixture(scope="module")
def push_joint(tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    """PushCube's unit with the fewest negatives of each split, in pd_joint_pos: what training and mining need."""
    small = fmt.load(reference_subset(tmp_path_factory.mktemp("push") / "set", tasks=("PushCube-v1",)))
    out, _ = convert(small, "pd_joint_pos", tmp_path_factory.mktemp("push-joint") / "set")
    return fmt.load(out)


def test_a_model_trained_on_a_converted_set_records_its_mode_and_is_audited_there(push_joint: fmt.AuditSet,
                                                                                 source: fmt.AuditSet,
                                                                                 tmp_path: Path) -> None:
    from worldmodel_audit.evaluation import audit
    from worldmodel_audit.models import train as tr
    from worldmodel_audit.models.spec import load_model

    trained = tr.train(push_joint, tr.TrainConfig(model="gru", steps=3, hidden=16, latent=4), progress=False)
    path = tr.save(trained, tmp_path / "joint.safetensors")
    model = load_model(str(path))
    assert model.control_mode == "pd_joint_pos" and trained.model.config["control_mode"] == "pd_joint_pos"
    result = audit.run(model, push_joint.path)
    assert len(result.units) == 1 and np.isfinite(result.metrics["pfpr"])
    with pytest.raises(AuditError, match="takes pd_joint_pos actions"):
        audit.run(model, source.path)  # the end-effector set it was not trained on


def test_mining_a_converted_set_stores_picks_in_its_action_space(push_joint: fmt.AuditSet, tmp_path: Path) -> None:
    from worldmodel_audit.engine import mining
    from worldmodel_audit.models import train as tr
    from worldmodel_audit.sim.rollout import Rollout

    valid = {(u.env_id, u.seed): u.positive for u in push_joint.units.values()}

    def stand_in_replay(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        """As tests/test_mining.py's: the unit's recorded rollout, succeeding only for a⁺ to within 0.05."""
        pos = valid[(env_id, seed)]
        assert actions.shape == pos.actions.shape == (50, 8)
        success = np.zeros(len(actions), bool)
        success[-1] = bool(np.max(np.abs(actions - pos.actions)) < 0.05)
        return Rollout(seed=seed, actions=np.asarray(actions, np.float32), obs=pos.obs.copy(), env_states={},
                       success=success, terminated=success.copy(), truncated=np.zeros(len(actions), bool),
                       predicates={k: np.asarray(v, bool) for k, v in pos.predicates.items()},
                       init_state_sha256=pos.init_state_sha256, goal=pos.goal.copy())

    cfg = tr.TrainConfig(model="gru", regime="planner-adversarial", steps=3, hidden=16, latent=4)
    config = mining.MiningConfig(rounds=1, planners=("shooting",), starts=("warm", "noise"), budget=3)
    mined = mining.planner_adversarial(push_joint, cfg, config, tmp_path / "mined", replay=stand_in_replay,
                                       progress=False)
    units = mined.mined_set.select(split="mined")
    negatives = [b for u in units for b in u.negatives]
    assert negatives and mined.mined_set.control_mode == "pd_joint_pos", mined.log
    assert all(b.actions.shape == (50, 8) for u in units for b in (u.positive, *u.negatives))
    assert mined.result.model.config["control_mode"] == "pd_joint_pos"


def test_the_image_model_example_trains_on_a_converted_set_and_is_audited_there(push_joint: fmt.AuditSet,
                                                                               tmp_path: Path) -> None:
    import importlib.util

    from worldmodel_audit.evaluation import audit
    from worldmodel_audit.models.spec import load_model

    script = Path(__file__).parents[1] / "example_suites" / "image_model" / "train_image_model.py"
    spec = importlib.util.spec_from_file_location("train_image_model", script)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert push_joint.observations is not None  # the conversion kept the source's start images
    model = example.train(push_joint, seconds=60, steps=2)
    path = example.save(model, tmp_path / "image_model.pt", push_joint.env_ids, push_joint.control_mode)
    loaded = load_model(str(path))
    assert loaded.observes == ("rgb",) and loaded.control_mode == "pd_joint_pos"
    result = audit.run(loaded, push_joint.path)  # Batch.rgb0 with [B, 50, 8] joint targets
    assert len(result.units) == 1 and np.isfinite(result.metrics["pfpr"])


def test_a_task_with_no_branch_kept_gets_no_file_and_a_set_with_none_is_refused(source: fmt.AuditSet,
                                                                              tmp_path: Path) -> None:
    from types import SimpleNamespace

    from worldmodel_audit.dataset.admission import Exclusion
    from worldmodel_audit.dataset.convert import Conversion, write_converted

    first = source.env_ids[0]
    kept = [b for b in source.branches if b.env_id == first]
    replayed = {(b.env_id, b.episode_id): SimpleNamespace(arrays=b.arrays) for b in kept}
    out = write_converted(source, kept, replayed, Conversion("pd_joint_pos"), [], tmp_path / "one-task")
    written = fmt.load(out)
    assert written.env_ids == [first] and len(written.branches) == len(kept)
    assert not any(out.glob(f"{source.env_ids[1]}*"))
    lost = [Exclusion(first, kept[0].seed, "label changed in pd_joint_pos")]
    with pytest.raises(AuditError, match="nothing is written; 1 exclusion"):
        write_converted(source, [], {}, Conversion("pd_joint_pos"), lost, tmp_path / "none")
    assert not (tmp_path / "none").exists()
