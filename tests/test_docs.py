"""The docs site builds offline with every warning an error (`sphinx-build -W -n`), and its generated reference
names every `wmaudit` command and option, every pytest option and ini name, every default and every facade name,
so a new one cannot be left out of it (the pages' own code runs in `pytest docs`: docs/conftest.py)."""

from __future__ import annotations

import argparse
import os
import posixpath
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO

import worldmodel_audit as wma
from worldmodel_audit.cli.app import build_parser
from worldmodel_audit.core import defaults

pytest.importorskip("sphinx", reason="the docs extra is not installed (scripts/setup.sh installs it)")


def build_site(out: Path) -> Path:
    """The site, built as `make docs` builds it, into `out`."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(REPO / "src"), str(REPO))), "PYTHONWARNINGS": "ignore"}
    res = subprocess.run([sys.executable, "-m", "sphinx", "-W", "-n", "--keep-going", "-q", "-b", "html",
                          "-d", str(out / "doctrees"), str(REPO / "docs"), str(out / "html")],
                         capture_output=True, text=True, cwd=REPO, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-6000:]
    return out / "html"


def inventory(site: Path) -> dict[str, dict[str, Any]]:
    """The site's objects.inv: {role: {name: entry}} of every object the pages define."""
    from sphinx.util.inventory import InventoryFile

    with (site / "objects.inv").open("rb") as f:
        inv = InventoryFile.load(f, "", posixpath.join)
    return getattr(inv, "data", inv)


def commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """(command path, parser) of `wmaudit` and every subcommand of it, nested ones too."""
    out = [(path, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += commands(sub, (*path, name))
    return out


def missing_cli(site: Path) -> list[str]:
    """The commands and options of `wmaudit` the CLI reference lacks."""
    page = (site / "reference" / "cli.html").read_text()
    options = inventory(site)["std:cmdoption"]  # named `<program, dashed>.<option>`
    missing = []
    for path, parser in commands(build_parser()):
        program = "-".join(("wmaudit", *path))
        if path and f'<section id="{program}"' not in page:
            missing.append(program)
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            missing += [f"{program}.{name}" for name in action.option_strings or [action.metavar or action.dest]
                        if f"{program}.{name}" not in options]
    return missing


class _Recorder:
    """pytest's Parser as the plugin sees it: what it registers."""

    def __init__(self) -> None:
        self.ini: list[str] = []
        self.flags: list[str] = []

    def addini(self, name: str, *args: Any, **kwargs: Any) -> None:
        self.ini.append(name)

    def getgroup(self, *args: Any) -> _Recorder:
        return self

    def addoption(self, flag: str, **kwargs: Any) -> None:
        self.flags.append(flag)


def missing_pytest(site: Path) -> list[str]:
    """The plugin's options and ini names the pytest reference lacks."""
    from pytest_plugin import options, plugin

    rec = _Recorder()
    plugin.pytest_addoption(rec)  # the ini names, as pytest registers them
    options.add_command_line(rec)  # the command-line options, after the initial conftests
    inv = inventory(site)
    assert rec.flags and rec.ini
    return ([f for f in rec.flags if f"pytest.{f}" not in inv["std:cmdoption"]] +
            [n for n in rec.ini if n not in inv["std:confval"]])


def missing_defaults(site: Path) -> list[str]:
    """The constants of `core.defaults` the defaults reference lacks."""
    names = [n for n in vars(defaults) if n.isupper()]
    data = inventory(site)["py:data"]
    assert names
    return [n for n in names if f"worldmodel_audit.core.defaults.{n}" not in data]


def missing_facade(site: Path) -> list[str]:
    """The facade names the API reference lacks (each under the name of its defining module)."""
    inv = inventory(site)
    documented = {name for role in ("py:function", "py:class", "py:exception", "py:data", "py:module")
                  for name in inv.get(role, {})}
    return [name for name, (module, attribute) in wma._EXPORTS.items()
            if (module if attribute is None else f"{module}.{attribute}") not in documented]


def test_the_site_builds_and_its_reference_names_everything(tmp_path: Path) -> None:
    """One test (so xdist never builds the site twice): the build, then what its generated reference holds."""
    site = build_site(tmp_path)
    assert (site / "index.html").is_file() and (site / "tutorial" / "first-audit.html").is_file()
    missing = {"wmaudit": missing_cli(site), "pytest": missing_pytest(site), "defaults": missing_defaults(site),
               "facade": missing_facade(site)}
    assert missing == {"wmaudit": [], "pytest": [], "defaults": [], "facade": []}


def test_a_page_that_would_leave_a_block_unrun_is_refused(tmp_path: Path) -> None:
    from docs.conftest import check_conventions

    page = tmp_path / "page.md"
    page.write_text("# P\n\n```sh\nls\n```\n\n```\nplain\n```\n\n<!-- skip: next -->\n```bash\nmake audit\n```\n\n"
                    "<!-- skip: start -->\n\n<!-- skip: next -->\n<!-- why: takes minutes; test_x runs it -->\n"
                    "```bash\nmake audit\n```\n\n```{toctree}\nx\n```\n\n```text\nout\n```\n")
    problems = check_conventions(page)
    assert [p.split(":")[0] for p in problems] == ["line 3", "line 7", "line 11", "line 16"], problems


def test_the_hints_point_at_docs_sections_that_exist() -> None:
    """A refusal's hint names the docs page and section that hold the next step (the README no longer holds the
    how-tos): every page the code names exists, and each hint's section is a heading of its page."""
    from worldmodel_audit.models.checkpoint import WEIGHTS_ONLY_HINT
    from worldmodel_audit.models.exported import SIGNATURE_HINT

    for hint in (SIGNATURE_HINT, WEIGHTS_ONLY_HINT):
        page, section = re.search(r"(docs/[\w/.-]+\.md), '([^']+)'", hint).groups()
        assert f"\n## {section}\n" in (REPO / page).read_text(), hint
    sources = [p for folder in ("src", "pytest_plugin") for p in (REPO / folder).rglob("*.py")]
    assert not [str(p) for p in sources if "README" in p.read_text()]
    named = {m for p in sources for m in re.findall(r"docs/[\w/.-]+\.md", p.read_text())}
    assert named and not [m for m in named if not (REPO / m).is_file()]


def test_a_real_audit_report_matches_its_documented_schema() -> None:
    import toy_models

    from worldmodel_audit.core.validation import check_document
    from worldmodel_audit.dataset import format as fmt
    from worldmodel_audit.evaluation import audit
    from worldmodel_audit.evaluation.report_schema import REPORT
    from worldmodel_audit.models.protocol import LoadedModel
    from worldmodel_audit.models.scoring import score_audit_set

    model = "ActionBlind"  # scores that differ per unit: every part of the report is filled in
    aset = fmt.load(fmt.REFERENCE_SET, verify=False)
    loaded = LoadedModel(getattr(toy_models, model)(), f"tests/toy_models.py:{model}", model)
    doc = audit.report_json(audit.evaluate(loaded, aset, score_audit_set(loaded, aset, None)))
    check_document(doc, REPORT, f"{model}'s report")  # an AuditError naming the first field that differs
    assert set(REPORT["required"]) <= set(doc)
