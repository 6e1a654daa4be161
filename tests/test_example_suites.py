"""The example suites run as a user would run them: `pytest example_suites/<file> --world-model=...`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import REPO, stamped

SUITES = sorted((REPO / "example_suites").glob("test_*.py"))
ORACLE = f"{Path(__file__).with_name('toy_models.py')}:oracle"


def test_there_are_at_least_three_suites() -> None:
    assert len(SUITES) >= 3


def test_every_example_suite_passes_with_the_label_oracle(tmp_path: Path) -> None:
    """Every suite passes against the label oracle, each judged on its own test cases: one pytest run over all of
    them, as a user runs several suites at once (one interpreter, torch and simulator start, one scoring of the set,
    instead of one per suite)."""
    import xml.etree.ElementTree as ET

    junit = tmp_path / "suites.xml"
    res = subprocess.run([sys.executable, "-m", "pytest", *map(str, SUITES), f"--world-model={ORACLE}", "-q",
                          "-p", "no:cacheprovider", f"--audit-cache-dir={stamped(tmp_path / 'cache')}",
                          f"--junitxml={junit}"], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stdout[-3000:]
    cases = list(ET.parse(junit).getroot().iter("testcase"))
    for suite in SUITES:
        own = [c for c in cases if c.get("classname", "").split(".")[-1] == suite.stem]
        failed = [c.get("name") for c in own if c.find("failure") is not None or c.find("error") is not None]
        passed = [c for c in own if c.find("skipped") is None and c.get("name") not in failed]
        assert passed and not failed, (suite.name, failed, res.stdout[-3000:])


def test_family_bounds_suite_catches_a_constant_scorer(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "pytest", str(REPO / "example_suites" / "test_family_bounds.py"),
                          f"--world-model={Path(__file__).with_name('toy_models.py')}:constant", "-q",
                          "-p", "no:cacheprovider", f"--audit-cache-dir={stamped(tmp_path)}"],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 1 and "pFPR[release_support]@95%ValTPR = 1.000" in res.stdout


def test_the_image_model_example_trains_and_is_audited(tmp_path: Path) -> None:
    """The whole path of example_suites/image_model: train on the shipped rgb0 (a few steps), save TorchScript,
    audit it with the built-in suite and a CEM attack (report-only: the model need not pass)."""
    import json
    import os

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    model = tmp_path / "image_model.pt"
    train = subprocess.run([sys.executable, str(REPO / "example_suites" / "image_model" / "train_image_model.py"),
                            "--out", str(model), "--steps", "20"], capture_output=True, text=True, env=env)
    assert train.returncode == 0 and "trained 20 steps" in train.stdout, train.stderr[-3000:]
    res = subprocess.run([sys.executable, "-m", "pytest", f"--world-model={model}", "-q", "-p", "no:cacheprovider",
                          f"--audit-cache-dir={stamped(tmp_path / 'cache')}", "--audit-report-only",
                          f"--audit-report={tmp_path / 'report.json'}", "--audit-planner", "cem",
                          "--audit-planner-budget", "16", "--audit-planner-shrink-budget", "1"],
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stdout[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["metrics"]["pair_auc"] is not None and not report["unsafe"]
    assert report["planner_attack"]["metrics"]["exploit_rate"]["n"] == 21  # CEM planned from every test start's rgb0
