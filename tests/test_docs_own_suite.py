"""The suite of docs/how-to/own-suite.md, written to a file as the page says, passes with its four named tests."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from conftest import REPO, session_env

ENV = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}", "PYTHONWARNINGS": "ignore"}
PAGE = REPO / "docs" / "how-to" / "own-suite.md"
NAMES = {"test_release_support_is_tight", "test_push_short_is_caught", "test_stack_grasp_timing_gap",
         "test_push_magnitude_edits_keep_the_plan_shape"}


def python_blocks(page: Path) -> list[str]:
    """The page's fenced ```python blocks, in order."""
    blocks = re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.S | re.M)
    assert blocks, f"no python block in {page}"
    return blocks


def test_the_own_suite_page_runs_and_its_four_tests_pass(tmp_path: Path) -> None:
    (tmp_path / "test_my_suite.py").write_text("\n\n".join(python_blocks(PAGE)))
    junit = tmp_path / "junit.xml"
    res = subprocess.run([sys.executable, "-m", "pytest", "test_my_suite.py",
                          "--world-model=reference:rssm-lite-pairwise-rank", "--audit-report-only", "-q", "-p",
                          "no:cacheprovider", f"--audit-cache-dir={tmp_path / 'cache'}", f"--junitxml={junit}"],
                         capture_output=True, text=True, cwd=tmp_path, env=session_env(ENV))
    cases = [c for c in ET.parse(junit).iter("testcase") if "test_my_suite" in c.get("classname", "")]
    assert {c.get("name").split("[")[0] for c in cases} == NAMES, res.stdout[-3000:]
    bad = [c.get("name") for c in cases if len(c)]  # a failure, error or skip child
    assert not bad, res.stdout[-3000:]
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
