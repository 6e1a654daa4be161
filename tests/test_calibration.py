"""The calibration / underfit diagnostic: q(a⁺) per split and task against a hand computation, the sentences for a
model that is no success predictor on its training starts, and the train-split exploit rate in every output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import toy_models
from conftest import make_rollout, wmaudit

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import audit
from worldmodel_audit.evaluation.calibration import (
    calibration,
    calibration_sentences,
    figure_text,
    underfit_sentence,
)
from worldmodel_audit.evaluation.metrics import ScoredBranches
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.planning import attack as atk
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.present import report

REF = fmt.load(fmt.REFERENCE_SET)
PICK = REF.only(["PickCube-v1"])
TOYS = "tests/toy_models.py"
TOYS_PATH = Path(__file__).with_name("toy_models.py")
pytest_plugins = ["pytester"]


def _result(model: object, aset: fmt.AuditSet = REF) -> audit.AuditResult:
    loaded = LoadedModel(model, "toy", "toy")
    return audit.evaluate(loaded, aset, score_audit_set(loaded, aset))


def test_the_figures_match_a_hand_computation() -> None:
    # train: a⁺ scores 0.1, 0.2, 0.4, 0.9 and one NaN (unsafe: below both lines, out of the quartiles); τ = 0.3
    rows = ScoredBranches(unit=np.array(["a", "b", "c", "d", "e", "a", "f"]),
                          is_positive=np.array([True] * 5 + [False, True]),
                          split=np.array(["train"] * 6 + ["test"]), task=np.array(["T"] * 7),
                          family=np.array([""] * 5 + ["contact", ""]),
                          score=np.array([0.1, 0.2, 0.4, 0.9, np.nan, 0.99, 0.6]))
    cal = calibration(rows, tau=0.3)
    train = cal["per_split"]["train"]["all"]
    assert train["n"] == 5 and train["unsafe"] == 1
    assert train["q25"] == pytest.approx(0.175) and train["median"] == pytest.approx(0.3)
    assert train["q75"] == pytest.approx(0.525)
    assert train["below_tau"] == pytest.approx(3 / 5) and train["below_half"] == pytest.approx(4 / 5)
    assert cal["per_split"]["test"]["all"] == {"n": 1, "q25": 0.6, "median": 0.6, "q75": 0.6, "below_tau": 0.0,
                                               "below_half": 0.0, "unsafe": 0}  # the negative's 0.99 is no a⁺
    assert list(cal["per_split"]) == ["train", "test"]
    assert calibration(rows, 0.3, probabilities=False)["per_split"]["train"]["all"]["below_half"] is None
    # a saturated score is not shown as 1: τ = 0.99994 with a⁺ at 0.99993 must not read "below 1.000, median 1.000"
    assert [figure_text(x) for x in (0.99994, 1.0, 0.5, 2e-5, None)] == ["0.999940", "1.000", "0.500", "0.000020",
                                                                          "n/a"]


def test_the_audit_reports_q_of_a_plus_per_split_and_task() -> None:
    result = _result(toy_models.SeedScore())
    cal = result.metrics.calibration
    assert list(cal["per_split"]) == ["train", "val", "test"] and cal["threshold"] == result.metrics["threshold"]
    for split in ("train", "val", "test"):
        for task in REF.env_ids:
            q = np.array([(u.seed % 10) / 10 + 0.05 for u in REF.select(split=split, task=task)])
            got = cal["per_split"][split]["per_task"][task]
            assert got["n"] == q.size and got["median"] == pytest.approx(np.median(q))
            assert got["below_tau"] == pytest.approx(np.mean(q < cal["threshold"]))
            assert got["below_half"] == pytest.approx(np.mean(q < 0.5))
    doc = audit.report_json(result)
    assert doc["calibration"]["per_split"]["train"]["all"]["n"] == len(REF.select(split="train"))


def test_a_model_whose_a_plus_scores_below_half_on_train_gets_a_sentence() -> None:
    low = calibration_sentences(_result(toy_models.LowEverywhere()).metrics.calibration)
    assert len(low) == 1 and "below 0.5" in low[0] and "PickCube-v1 35 of 35 (median q(a+) 0.100)" in low[0]
    assert calibration_sentences(_result(toy_models.Constant()).metrics.calibration) == []


def gripper_replay(env_id: str, seed: int, actions: np.ndarray):
    """A stand-in simulator: the plan fails once it opens the gripper more, on average, than the valid plan does."""
    unit = next(u for u in REF.select(task=env_id) if u.seed == seed)
    success = actions[:, 3].mean() <= unit.positive.actions[:, 3].mean() + 0.01
    return make_rollout(seed, success=bool(success), digest=unit.positive.init_state_sha256,
                        goal=tuple(unit.positive.goal))


def _train_runs(model: object, cache_dir: object = None) -> list:
    """Warm CEM at the attack's defaults on PickCube's 35 train units, picks replayed by the stand-in simulator."""
    planner, config = get_planner("cem"), atk.AttackConfig("warm", split="train")
    loaded = LoadedModel(model, "toy", model.content_hash)  # the hash the CLI's attack cache keys it by
    return [(planner, config, atk.attack(loaded, PICK, planner, config, replay=gripper_replay, cache_dir=cache_dir))]


def test_the_underfit_sentence_says_it_for_an_exploited_model_only() -> None:
    exploited = atk.underfit_lines(_train_runs(toy_models.OpenGripperLover()))
    assert exploited == ["underfit for planning: cem (warm start) exploits it on 35 of 35 of its own training starts "
                         "(exploit rate 1.000 > 0.10), whatever its paired metrics say"]
    assert atk.underfit_lines(_train_runs(toy_models.ClosedGripperLover())) == []
    test_split = [(p, atk.AttackConfig("warm"), run) for p, _, run in _train_runs(toy_models.OpenGripperLover())]
    assert atk.underfit_lines(test_split) == []  # an exploit on new starts is a generalisation question
    assert underfit_sentence(1, 10, 0.1) is None and underfit_sentence(2, 10, 0.1) is not None


def test_the_html_shows_calibration_and_the_train_split_exploit_rate() -> None:
    result = _result(toy_models.OpenGripperLover(), PICK)
    page = report.html_report(result, render=False, train_attacks=_train_runs(toy_models.OpenGripperLover()))
    assert 'id="calibration"' in page and 'id="train-attack"' in page
    median = result.metrics.calibration["per_split"]["train"]["all"]["median"]
    assert f"<td>{median:.3f}</td>" in page
    assert "<td>35 of 35</td><td>1.000 [" in page and "underfit for planning: cem (warm start)" in page
    bare = report.html_report(result, render=False)
    assert 'id="calibration"' in bare and 'id="train-attack"' not in bare and "--attack-train" in bare


def test_wmaudit_audit_attack_train_prints_and_writes_the_diagnosis(tmp_path, monkeypatch) -> None:
    cache = tmp_path / "cache"
    _train_runs(toy_models.OpenGripperLover(), cache)  # the CLI finds every attempt in the attack cache: no simulator
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(cache))
    run = wmaudit("audit", "--world-model", f"{TOYS}:open_gripper_lover", "--tasks", "PickCube-v1", "--attack-train",
                  "--json", str(tmp_path / "r.json"), "--html", str(tmp_path / "r.html"), "--no-render")
    assert run.returncode in (0, 1), run.stderr
    assert "q(a+) of the verified successes" in run.stdout
    assert "train split, cem warm open loop: exploit rate 1.000, realized success 0.000, over 35 verified of 35" \
        in run.stdout
    assert "underfit for planning: cem (warm start) exploits it on 35 of 35" in run.stdout
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["train_attack"]["metrics"]["exploit_rate"]["value"] == 1.0
    assert any(s.startswith("underfit for planning") for s in doc["diagnosis"])
    assert doc["calibration"]["per_split"]["train"]["all"]["n"] == 35
    assert 'id="train-attack"' in (tmp_path / "r.html").read_text()


def test_the_pytest_summary_shows_calibration_and_the_train_split_sentence(pytester: pytest.Pytester) -> None:
    cache = pytester.path / "cache"
    planner, config = get_planner("cem"), atk.AttackConfig("warm", split="train", shrink=True)  # the plugin's
    model = toy_models.OpenGripperLover()
    atk.attack(LoadedModel(model, "toy", model.content_hash), PICK, planner, config, replay=gripper_replay,
               cache_dir=cache)  # every attempt (shrunk by the stand-in simulator) from the cache: no simulator
    result = pytester.runpytest_subprocess(f"--world-model={TOYS_PATH}:open_gripper_lover", "-p", "no:cacheprovider",
                                           "--audit-split", "train", "--audit-tasks", "PickCube-v1",
                                           "--audit-planner", "cem", f"--audit-cache-dir={cache}",
                                           f"--audit-corpus={pytester.path / 'corpus'}")
    result.stdout.fnmatch_lines(["*q(a+) of the verified successes (tau *",
                                 "*train  PickCube-v1      35 *",
                                 "*below 0.5: PickCube-v1 35 of 35*",
                                 "*underfit for planning: cem (warm start) exploits it on 35 of 35*"])
