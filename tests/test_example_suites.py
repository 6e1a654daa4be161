"""The example suites run as a user would run them: `pytest example_suites/<file> --world-model=...`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, stamped

SUITES = sorted((REPO / "example_suites").glob("test_*.py"))
ORACLE = f"{Path(__file__).with_name('toy_models.py')}:oracle"


def test_there_are_at_least_three_suites() -> None:
    assert len(SUITES) >= 3


@pytest.mark.parametrize("suite", SUITES, ids=[s.name for s in SUITES])
def test_example_suite_passes_with_the_label_oracle(suite: Path, tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "pytest", str(suite), f"--world-model={ORACLE}", "-q",
                          "-p", "no:cacheprovider", f"--audit-cache-dir={stamped(tmp_path)}"],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stdout[-3000:]
    assert " passed" in res.stdout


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
