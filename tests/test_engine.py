"""The data engine on real ManiSkill: `wmaudit mine` on a user's TorchScript model writes a set that `wmaudit show`
and ManiSkill's replay tool read, never mines a val/test seed or start, resumes after a kill to the same hash, and
its labels are what the planner picked and valued next."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import requires_sim, wmaudit
from replay_tool import run_replay_tool

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.engine import labeling as engine

pytestmark = [requires_sim, pytest.mark.sim]
HERE = Path(__file__).resolve().parent / "user_models"
sys.path.insert(0, str(HERE))
from tiny_wm import TinyWorldModel  # noqa: E402

SMALL = ("--tasks", "PushCube-v1", "--bases-per-task", "2", "--labels", "3", "--budget", "33")


@pytest.fixture(scope="module")
def scripted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A user's model saved as TorchScript (the kind of file `pytest --world-model` audits)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "scripted.pt"
    torch.jit.script(TinyWorldModel().eval()).save(str(path))
    return path


@pytest.fixture(scope="module")
def mined(scripted: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[fmt.AuditSet, dict]:
    out = tmp_path_factory.mktemp("mined") / "set"
    res = wmaudit("mine", "--world-model", str(scripted), *SMALL, "--json", str(out.with_suffix(".json")),
                  "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "mined" in res.stdout and "exploits per simulator label" in res.stdout
    return fmt.load(out), json.loads(out.with_suffix(".json").read_text())


def test_a_mined_set_holds_the_labels_the_run_reports(mined: tuple[fmt.AuditSet, dict]) -> None:
    aset, summary = mined
    labels = list(engine.labels_of(aset))
    assert summary["labels"] == len(labels) == 2 * 2 * 3  # bases x starts (warm, cold) x labels per run
    assert summary["failures"] == sum(not lab.success for lab in labels)
    assert summary["exploits"] == sum(lab.exploit for lab in labels)
    assert {u.split for u in aset.units.values()} == {fmt.MINED_SPLIT}
    assert {(lab.planner, lab.start) for lab in labels} == {("cem", "warm"), ("cem", "cold")}
    for base in [u for u in aset.units.values() if "-mined-" not in u.unit_id]:  # the fresh bases
        assert base.positive.success and base.positive.phases  # an expert a⁺, admitted as the builder admits
        for neg in base.negatives:
            assert neg.operator == "planner-cem" and neg.family == "planner" and not neg.success
            assert neg.init_state_sha256 == base.positive.init_state_sha256  # replayed from the base's start
    ranks = sorted(lab.rank for lab in labels if lab.start == "warm" and lab.seed == labels[0].seed)
    assert ranks == [0, 1, 2]  # the pick, then its two runners-up
    run = [lab for lab in labels if lab.start == "warm" and lab.seed == labels[0].seed]
    assert [lab.q for lab in sorted(run, key=lambda lab: lab.rank)] == sorted((lab.q for lab in run), reverse=True)


def test_show_and_maniskill_replay_trajectory_read_a_mined_set(mined: tuple[fmt.AuditSet, dict],
                                                              tmp_path: Path) -> None:
    import h5py

    aset, _ = mined
    shown = wmaudit("show", "--set", str(aset.path))
    assert shown.returncode == 0 and "mined" in shown.stdout, shown.stderr[-2000:]
    res = run_replay_tool(aset.path, "PushCube-v1", tmp_path, 4)
    assert res.returncode == 0, res.stderr[-2000:]
    episodes = json.loads((tmp_path / "PushCube-v1.json").read_text())["episodes"][:4]
    with h5py.File(tmp_path / "PushCube-v1.state.pd_ee_delta_pos.physx_cpu.h5") as replayed:
        for i, ep in enumerate(episodes):
            assert bool(replayed[f"traj_{i}/success"][-1]) == ep["success"], ep["unit_id"]


def test_mining_never_uses_a_val_or_test_seed(scripted: Path, tmp_path: Path) -> None:
    ref = fmt.load(fmt.REFERENCE_SET)
    held = sorted(u.seed for u in ref.select(task="PushCube-v1") if u.split in ("val", "test"))
    first = held[0]  # start right on a held-out seed: it and every other held-out one is skipped
    out = tmp_path / "near"
    res = wmaudit("mine", "--world-model", str(scripted), "--tasks", "PushCube-v1", "--bases-per-task", "3",
                  "--labels", "1", "--budget", "9", "--first-seed", str(first), "--json", str(tmp_path / "s.json"),
                  "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    aset = fmt.load(out)
    seeds = {b.seed for b in aset.branches}
    assert seeds and not seeds & set(held), seeds
    starts = {b.init_state_sha256 for b in aset.branches}
    assert not starts & {u.positive.init_state_sha256 for u in ref.units.values() if u.split in ("val", "test")}
    assert json.loads((tmp_path / "s.json").read_text())["skipped_seeds"] >= 1
    again = wmaudit("mine", "--world-model", str(scripted), "--tasks", "PushCube-v1", "--bases-per-task", "1",
                    "--labels", "1", "--budget", "9", "--first-seed", str(min(seeds)), "--exclude", str(out),
                    "--out", str(tmp_path / "other"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert not {b.seed for b in fmt.load(tmp_path / "other").branches} & seeds  # --exclude SET: none of its seeds


def test_a_killed_mining_run_resumes_to_the_same_hash(scripted: Path, mined: tuple[fmt.AuditSet, dict],
                                                      tmp_path: Path) -> None:
    out = tmp_path / "killed"
    partial = out.with_name("killed.partial")
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen([sys.executable, "-m", "worldmodel_audit.cli", "mine", "--world-model", str(scripted),
                             *SMALL, "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not list(partial.glob("shards/*/*.npz")) and proc.poll() is None:  # bounded by the run's end
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(partial.glob("shards/*/*.npz")), "the run finished no seed before it was killed"
    with pytest.raises(fmt.AuditSetError):
        fmt.load(out)
    resumed = wmaudit("mine", "--world-model", str(scripted), *SMALL, "--out", str(out))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert fmt.load(out).content_hash == mined[0].content_hash  # the uninterrupted run's set, bit for bit here
    assert "reused" in resumed.stdout and not partial.exists()


def test_a_mining_run_with_other_settings_is_refused_and_bad_input_is_one_line(scripted: Path, tmp_path: Path) -> None:
    partial = tmp_path / "x.partial"
    partial.mkdir()
    (partial / "config.json").write_text(json.dumps({"config": {"labels": 99}}))
    res = wmaudit("mine", "--world-model", str(scripted), *SMALL, "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "unfinished mining run with other settings" in res.stderr
    bad = wmaudit("mine", "--world-model", str(scripted), "--planner", "nope", "--out", str(tmp_path / "y"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    constant = Path(__file__).resolve().parent / "toy_models.py"
    grad = wmaudit("mine", "--world-model", f"{constant}:constant", "--planner", "grad", "--tasks", "PushCube-v1",
                   "--out", str(tmp_path / "z"))
    assert grad.returncode == 2 and "action gradients" in grad.stderr


def test_the_python_api_mines_and_iterates_over_the_same_records(scripted: Path, mined: tuple[fmt.AuditSet, dict],
                                                                 tmp_path: Path) -> None:
    import worldmodel_audit as wma

    config = wma.MineConfig(("PushCube-v1",), bases_per_task=2, labels=3, budget=33)
    done = wma.mine(str(scripted), tmp_path / "api", config)
    assert fmt.load(done.path).content_hash == mined[0].content_hash  # the CLI's set, from the same settings
    assert list(done) == list(engine.labels_of(mined[0])) and done.labels == mined[1]["labels"]


def test_the_planner_keeps_its_runners_up_best_first_and_distinct() -> None:
    from worldmodel_audit.planning.planners import CEM

    rng = np.random.default_rng(0)
    target = rng.uniform(-1, 1, (50, 4)).astype(np.float32)

    def score(c: np.ndarray) -> np.ndarray:
        return -np.abs(c - target).mean(axis=(1, 2))

    result = CEM(iterations=3, samples=32, elites=6).plan(score, np.zeros((50, 4), np.float32), 97, rng, keep=5)
    assert result.runners_up.shape == (5, 50, 4) and len({c.tobytes() for c in result.runners_up}) == 5
    assert all(not np.array_equal(c, result.pick) for c in result.runners_up)
    assert list(result.runner_up_scores) == sorted(result.runner_up_scores, reverse=True)
    assert result.runner_up_scores[0] <= result.score
    np.testing.assert_allclose(result.runner_up_scores, score(result.runners_up), rtol=1e-6)


def test_a_small_model_trained_on_mined_labels_is_exploited_less_on_its_train_starts(tmp_path: Path) -> None:
    """One round of the engine by hand: mine fresh starts against a small GRU, retrain it with those labels, mine
    the same starts (same planner seeds) again: the planners find fewer exploits there."""
    from worldmodel_audit.models.spec import ModelSpec
    from worldmodel_audit.models.train import TrainConfig, save, train

    task = "PushCube-v1"
    aset = fmt.load(fmt.REFERENCE_SET).only([task])
    cfg = TrainConfig(model="gru", regime="pairwise-rank", steps=300, hidden=32, latent=8)
    mining = engine.MineConfig((task,), ("cem",), ("warm", "cold"), bases_per_task=4, labels=16, budget=128)
    exploits = []
    for name, mined in (("before", []), ("after", None)):
        if mined is None:
            mined = [fmt.load(tmp_path / "mined-before")]
        ckpt = save(train(aset, cfg, progress=False, mined=mined), tmp_path / f"{name}.safetensors")
        done = engine.mine(ModelSpec(str(ckpt)), tmp_path / f"mined-{name}", mining, progress=False)
        assert done.labels == 4 * 2 * 16 and done.bases == 4
        exploits.append(done.exploits)
    starts = [{b.init_state_sha256 for b in fmt.load(tmp_path / f"mined-{n}").branches} for n in ("before", "after")]
    assert starts[0] == starts[1]  # the same fresh starts: the ones the second model was trained on
    assert exploits[0] >= 8 and exploits[1] <= exploits[0] / 2, exploits


def test_the_engine_rounds_mine_fresh_seeds_retrain_choose_on_val_and_resume(tmp_path: Path) -> None:
    """`engine.dagger.engine_rounds` at its smallest: round 0 trains, round 1 mines fresh seeds against it and
    retrains on them; a second call reuses every checkpoint, mined set and val figure."""
    from worldmodel_audit.engine.dagger import EngineConfig, engine_rounds
    from worldmodel_audit.models.train import TrainConfig

    aset = fmt.load(fmt.REFERENCE_SET).only(["PushCube-v1"])
    cfg = EngineConfig(schedule=(1,), planners=("cem",), starts=("warm",), labels=2, budget=9)
    train_cfg = TrainConfig(model="gru", steps=20, hidden=16)
    run = engine_rounds(aset, train_cfg, cfg, tmp_path, progress=False)
    assert [c.name for c in run.checkpoints] == ["round0.safetensors", "round1.safetensors"]
    assert run.chosen in (0, 1) and [e["labels"] for e in run.log] == [0, 2]
    assert set(run.val[1]["exploit_rate"]) == {"cem-warm"}
    held = {u.seed for u in aset.units.values() if u.split in ("val", "test")}
    mined_seeds = {b.seed for b in run.mined[0].branches}
    assert min(mined_seeds) >= cfg.first_seed and not mined_seeds & held
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("round*")}
    again = engine_rounds(aset, train_cfg, cfg, tmp_path, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("round*")} == stamps  # nothing trained again
    assert again.val == run.val and again.mined[0].content_hash == run.mined[0].content_hash
