"""CLI error handling: one readable line and exit code 2 for bad input, no traceback."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import wmaudit


def test_show_on_a_wrong_path(tmp_path: Path) -> None:
    res = wmaudit("show", "--set", str(tmp_path / "missing"))
    assert res.returncode == 2
    assert "not a directory" in res.stderr and "Traceback" not in res.stderr


def test_show_on_a_corrupted_set(fake_set: Path) -> None:
    (fake_set / "Fake-v1.h5").write_bytes(b"garbage")
    res = wmaudit("show", "--set", str(fake_set))
    assert res.returncode == 2
    assert "Fake-v1.h5" in res.stderr and "Traceback" not in res.stderr


def test_show_counts_come_from_the_data(fake_set: Path) -> None:
    res = wmaudit("show", "--set", str(fake_set), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["counts"] == {"bases": 3, "negatives": 6, "random_failures": 0}
    assert out["splits"] == {"train": 1, "val": 1, "test": 1}
    assert out["per_family"] == {"contact": 6} and out["exclusions"] == {}


def test_build_rejects_unknown_task(tmp_path: Path) -> None:
    res = wmaudit("build", "--tasks", "Nope-v1", "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "unknown task 'Nope-v1'" in res.stderr


def test_every_option_has_help_and_there_is_a_version() -> None:
    import argparse

    from worldmodel_audit.cli.app import build_parser

    def missing(p: argparse.ArgumentParser, path: str) -> list[str]:
        out = []
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    out += missing(sub, f"{path} {name}")
            elif not action.help and action.dest != "help":
                out.append(f"{path} {action.option_strings or action.dest}")
        return out

    assert missing(build_parser(), "wmaudit") == []
    res = wmaudit("--version")
    assert res.returncode == 0 and res.stdout.startswith("wmaudit (worldmodel-audit) ")


def test_ctrl_c_in_a_resumable_run_says_where_its_finished_work_is_kept(capsys, tmp_path: Path) -> None:
    from worldmodel_audit.cli import common as cli

    class Interrupted:
        partial = tmp_path / "out.partial"

        def run(self) -> None:
            raise KeyboardInterrupt

    class Finished(Interrupted):
        def run(self) -> str:
            return "done"

    assert cli._resumable(Interrupted(), "seeds") is None
    said = capsys.readouterr().err
    assert f"finished seeds are kept in {tmp_path / 'out.partial'}" in said and "re-run the same command" in said
    assert cli._resumable(Finished(), "units") == "done" and capsys.readouterr().err == ""


def test_the_command_line_starts_without_torch_or_the_simulator() -> None:
    """Building the parser imports no command's heavy dependencies (torch alone is ~3 s of every `wmaudit` start):
    a usage error, `--help` or `show` never pays for them."""
    import subprocess
    import sys

    probe = ("import sys; from worldmodel_audit.cli.app import build_parser; build_parser(); "
             "print(sorted(m for m in ('torch', 'mani_skill', 'sapien') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["[]"]
