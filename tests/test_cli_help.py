"""`wmaudit --help` and every subcommand's `--help` match their golden text in tests/data/cli_help/.

Each golden file is named by its command path (`wmaudit.txt`, `build.txt`, `corpus-list.txt`). The help is
produced in-process at 100 columns. After an intended change of the help, regenerate every golden with
`WMAUDIT_UPDATE_HELP=1 pytest -p no:xdist tests/test_cli_help.py` (it also deletes the goldens of
commands that are gone) and review the diff.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import pytest

from worldmodel_audit.cli import main
from worldmodel_audit.cli.app import build_parser

GOLDEN = Path(__file__).parent / "data" / "cli_help"
UPDATE = os.environ.get("WMAUDIT_UPDATE_HELP") == "1"


def command_paths(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command path of `parser`: () for `wmaudit` itself, then each subcommand's, nested ones too."""
    out = [path]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += command_paths(sub, (*path, name))
    return out


def golden_name(path: tuple[str, ...]) -> str:
    return "-".join(path or ("wmaudit",)) + ".txt"


PATHS = command_paths(build_parser())


def help_text(path: tuple[str, ...], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> str:
    """What `wmaudit PATH --help` prints, at 100 columns."""
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as exit_:
        main([*path, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("path", PATHS, ids=golden_name)
def test_help_is_unchanged(path: tuple[str, ...], monkeypatch: pytest.MonkeyPatch,
                           capsys: pytest.CaptureFixture) -> None:
    text = help_text(path, monkeypatch, capsys)
    assert text.startswith(f"usage: {' '.join(('wmaudit', *path))}")
    golden = GOLDEN / golden_name(path)
    if UPDATE:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        golden.write_text(text)
    assert text == golden.read_text()


def test_the_golden_files_are_the_commands_of_the_parser() -> None:
    """Runs after the per-command tests, so that an update has written every golden first."""
    if UPDATE:
        for stale in {p.name for p in GOLDEN.glob("*.txt")} - {golden_name(p) for p in PATHS}:
            (GOLDEN / stale).unlink()
    assert {p.name for p in GOLDEN.glob("*.txt")} == {golden_name(p) for p in PATHS}
