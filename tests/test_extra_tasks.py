"""CI runs the example plug-in's suite (example_suites/extra_tasks), installed by the setup script."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest
from conftest import REPO, requires_sim

SUITE = REPO / "example_suites" / "extra_tasks" / "tests"


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("wmaudit_extra_tasks") is None,
                    reason="the example plug-in is not installed (scripts/setup.sh installs it)")
def test_the_example_plugin_suite_passes(tmp_path) -> None:
    run = subprocess.run([sys.executable, "-m", "pytest", str(SUITE), "-q", "-p", "no:cacheprovider",
                          "--basetemp", str(tmp_path / "t")], capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stdout[-4000:]
    assert " passed" in run.stdout
