"""`wmaudit init`: a starter suite a new user runs with `pytest`, red for the placeholder model, green for a good
one."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from conftest import REPO, session_env, stamped

TESTS = Path(__file__).resolve().parent
# this checkout (and the toy models) whatever the working directory
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(map(str, (REPO / "src", REPO, TESTS))), "PYTHONWARNINGS": "ignore"}


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, env=session_env(ENV))


def _pytest(folder: Path) -> tuple[subprocess.CompletedProcess, dict[str, bool]]:
    """Run the generated suite as a CI job would (`pytest`); its own tests' outcomes by name (True: passed)."""
    junit = folder / "junit.xml"
    res = _run("-m", "pytest", "-q", "-p", "no:cacheprovider", f"--audit-cache-dir={stamped(folder / 'cache')}",
               f"--junitxml={junit}", cwd=folder)
    cases = [c for c in ET.parse(junit).iter("testcase") if c.get("classname", "").startswith("tests.test_world")]
    return res, {c.get("name"): not any(child.tag in ("failure", "error") for child in c) for c in cases}


def test_init_writes_a_suite_that_runs_red_then_green(tmp_path: Path) -> None:
    made = _run("-m", "worldmodel_audit.cli", "init", cwd=tmp_path)
    assert made.returncode == 0, made.stderr
    files = ["wm_adapter.py", "conftest.py", "tests/test_world_model.py", "pyproject.toml"]
    assert all((tmp_path / name).is_file() for name in files)
    before = {name: (tmp_path / name).read_bytes() for name in files}
    again = _run("-m", "worldmodel_audit.cli", "init", cwd=tmp_path)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    assert {name: (tmp_path / name).read_bytes() for name in files} == before  # nothing was touched

    res, outcomes = _pytest(tmp_path)  # the placeholder scores every plan 0.5: pFPR 1
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:]
    assert "FAIL: pFPR" in res.stdout and "test_planner_gap" in (tmp_path / "junit.xml").read_text()
    assert outcomes["test_few_false_successes_in_every_family"] is False
    assert any(name.startswith("test_a_plan_that_never_releases") for name in outcomes)

    adapter = tmp_path / "wm_adapter.py"  # the user puts a good model in: here the simulator's own labels
    oracle = "    from toy_models import LabelOracle\n\n    return LabelOracle()\n"
    adapter.write_text(adapter.read_text().replace("    return MyWorldModel()\n", oracle))
    res, outcomes = _pytest(tmp_path)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert outcomes and all(outcomes.values()) and "PASS: every bound holds" in res.stdout


def test_init_beside_a_pyproject_leaves_it_and_prints_the_settings(tmp_path: Path) -> None:
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'mine'\n")
    made = _run("-m", "worldmodel_audit.cli", "init", "--dir", str(tmp_path / "."), cwd=REPO)
    assert made.returncode == 0, made.stderr
    assert (tmp_path / "pyproject.toml").read_text() == "[project]\nname = 'mine'\n"
    assert 'world_model = "wm_adapter.py:make"' in made.stdout and "left as it is" in made.stdout
    assert (tmp_path / "wm_adapter.py").is_file()


def test_init_names_the_file_pytest_reads_and_prints_its_syntax(tmp_path: Path, capsys) -> None:
    """Beside a .pytest.ini (which pytest reads before pyproject.toml), the settings to add are .pytest.ini's, in
    its [pytest] syntax; neither file is changed (issue 34)."""
    from worldmodel_audit import cli

    (tmp_path / ".pytest.ini").write_text("")
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'mine'\n")
    assert cli.main(["init", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"{tmp_path / '.pytest.ini'} exists and was left as it is" in out
    assert "[pytest]\nworld_model = wm_adapter.py:make\ntestpaths = tests" in out and "[tool.pytest" not in out
    assert (tmp_path / ".pytest.ini").read_text() == ""
    assert "tool.pytest" not in (tmp_path / "pyproject.toml").read_text()
