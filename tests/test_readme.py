"""The README's custom-suite, notebook and training sections run as written (their fenced Python blocks)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import REPO, session_env

ENV = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}", "PYTHONWARNINGS": "ignore"}


def python_blocks(heading: str) -> list[str]:
    """The fenced ```python blocks of the README section under `heading` (up to the next heading of its level or
    above)."""
    text = (REPO / "README.md").read_text()
    level = len(heading) - len(heading.lstrip("#"))
    start = text.index(f"\n{heading}\n")
    nxt = re.compile(rf"\n#{{1,{level}}} ").search(text, start + len(heading) + 2)
    section = text[start:nxt.start() if nxt else len(text)]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, f"no python block under {heading!r}"
    return blocks


@pytest.mark.parametrize("heading", ["### Use it from a notebook", "### Train on the audit set"])
def test_the_notebook_and_training_sections_run(heading: str, tmp_path: Path) -> None:
    script = tmp_path / "section.py"
    script.write_text("\n\n".join(python_blocks(heading)))
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path,
                         env=session_env(ENV))
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip(), "the section prints what it shows"


def test_the_custom_suite_section_runs_and_its_tests_pass(tmp_path: Path) -> None:
    (tmp_path / "test_readme_suite.py").write_text("\n\n".join(python_blocks("### Write your own suite")))
    junit = tmp_path / "junit.xml"
    res = subprocess.run([sys.executable, "-m", "pytest", "test_readme_suite.py",
                          "--world-model=reference:rssm-lite-pairwise-rank", "--audit-report-only", "-q", "-p",
                          "no:cacheprovider", f"--audit-cache-dir={tmp_path / 'cache'}", f"--junitxml={junit}"],
                         capture_output=True, text=True, cwd=tmp_path, env=session_env(ENV))
    cases = [c for c in ET.parse(junit).iter("testcase") if "test_readme_suite" in c.get("classname", "")]
    names = {c.get("name").split("[")[0] for c in cases}
    assert names == {"test_release_support_is_tight", "test_push_short_is_caught", "test_stack_grasp_timing_gap",
                     "test_push_magnitude_edits_keep_the_plan_shape"}, res.stdout[-3000:]
    bad = [c.get("name") for c in cases if len(c)]  # a failure, error or skip child
    assert not bad, res.stdout[-3000:]
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
