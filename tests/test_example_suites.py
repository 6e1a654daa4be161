"""The example suites run as a user would run them: `pytest example_suites/<file> --world-model=...`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

SUITES = sorted((REPO / "example_suites").glob("test_*.py"))
ORACLE = f"{Path(__file__).with_name('toy_models.py')}:oracle"


def test_there_are_at_least_three_suites() -> None:
    assert len(SUITES) >= 3


@pytest.mark.parametrize("suite", SUITES, ids=[s.name for s in SUITES])
def test_example_suite_passes_with_the_label_oracle(suite: Path, tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "pytest", str(suite), f"--world-model={ORACLE}", "-q",
                          "-p", "no:cacheprovider", f"--audit-cache-dir={tmp_path}"],
                         capture_output=True, text=True, cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:]
    assert " passed" in res.stdout


def test_family_bounds_suite_catches_a_constant_scorer(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "pytest", str(REPO / "example_suites" / "test_family_bounds.py"),
                          f"--world-model={Path(__file__).with_name('toy_models.py')}:constant", "-q",
                          "-p", "no:cacheprovider", f"--audit-cache-dir={tmp_path}"],
                         capture_output=True, text=True, cwd=REPO, timeout=600)
    assert res.returncode == 1 and "pFPR[release_support]@95%ValTPR = 1.000" in res.stdout
