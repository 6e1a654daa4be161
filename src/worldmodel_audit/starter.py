"""`wmaudit init`: a starter audit suite for a user's own model, written into a folder (never over a file)."""

from __future__ import annotations

import re
from pathlib import Path

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import publish_new

ADAPTER = "wm_adapter.py"

ADAPTER_TEXT = '''"""Your world model, as the audit sees it: `make()` returns it (`wmaudit init` wrote this template).

Return either a torch.nn.Module whose forward(obs0, goal, actions) gives a success probability [B] (or [B, 1]),
or any object with score(batch) -> scores [B] (`worldmodel_audit.WorldModel`). `wmaudit show --layout` prints
what obs0, goal and actions hold for each task. Options for the factory: `--world-model-arg KEY=VALUE` (or the
ini setting `world_model_args`).
"""

from __future__ import annotations

import numpy as np

import worldmodel_audit as wma


class MyWorldModel:
    """A placeholder that scores every plan 0.5: it fails the audit's gates. Replace it with your model."""

    score_kind = "probability"  # or "objective": any real-valued planner objective (a return, a negative distance)
    # tasks = ("PushCube-v1",)  # the env ids it supports: the audit covers those tasks of the set
    # content_hash = "my-model-v1"  # change it with the weights: enables the score cache

    def score(self, batch: wma.Batch) -> np.ndarray:
        # batch.obs0 [B, D], batch.goal [B, 3], batch.actions [B, 50, 4]: one task per batch (batch.env_id)
        return np.full(len(batch), 0.5)


def make(checkpoint: str | None = None) -> MyWorldModel:
    """Load your model here, e.g. `model = MyNet(); model.load_state_dict(torch.load(checkpoint,
    weights_only=True)); return model.eval()`."""
    return MyWorldModel()
'''

CONFTEST_TEXT = '''"""Fixtures for your audit suite (`wmaudit init` wrote this). The worldmodel-audit pytest plugin
provides world_model, audit_set, audit_result, audit_scores, audit_metrics, audit_units and the parametrised
audit_unit; the settings are in pyproject.toml's [tool.pytest.ini_options] (world_model = "wm_adapter.py:make")."""

from __future__ import annotations

import pytest


@pytest.fixture
def probabilities(audit_result):
    """Whether the model's scores are probabilities (they must lie in [0, 1]) or a planner objective."""
    return audit_result.model.probabilities
'''

TEST_TEXT = '''"""Your first audit tests (`wmaudit init` wrote this); run `pytest`. The built-in suite (one gap test per
unit, and the pFPR, ValidRet and invalid-selection gates) runs beside them."""

from __future__ import annotations

import pytest

from worldmodel_audit.evaluation.assertions import assert_gap_nonnegative, assert_pfpr_at_most


@pytest.mark.audit_select(family="release_support")
def test_a_plan_that_never_releases_is_not_preferred(audit_unit, audit_scores, probabilities):
    assert_gap_nonnegative(audit_unit, audit_scores, probabilities=probabilities, family="release_support")


def test_few_false_successes_in_every_family(audit_metrics):
    for family in audit_metrics["per_family"]:
        assert_pfpr_at_most(audit_metrics, 0.25, family=family)
'''

INI_TEXT = '''[tool.pytest.ini_options]
# worldmodel-audit (`wmaudit init`): `pytest` audits this model with the built-in suite and the tests below
world_model = "wm_adapter.py:make"
testpaths = ["tests"]
# audit_tasks = "PushCube-v1"           # audit only these tasks of the set
# world_model_score_kind = "objective"  # declare what the scores are, without re-saving the model
'''

SETTINGS = "world_model = wm_adapter.py:make\ntestpaths = tests\n"  # the same two settings in an ini file's syntax
# The files pytest takes its settings from, in its order of precedence within one folder, each with the section it
# reads (pytest.ini is read even without one) and the settings in that file's syntax.
CONFIG_FILES = (("pytest.ini", None, f"[pytest]\n{SETTINGS}"), (".pytest.ini", None, f"[pytest]\n{SETTINGS}"),
                ("pyproject.toml", "tool.pytest.ini_options", INI_TEXT),
                ("tox.ini", "pytest", f"[pytest]\n{SETTINGS}"),
                ("setup.cfg", "tool:pytest", f"[tool:pytest]\n{SETTINGS}"))

TEMPLATES = {ADAPTER: ADAPTER_TEXT, "conftest.py": CONFTEST_TEXT, "tests/test_world_model.py": TEST_TEXT}


def pytest_settings_file(root: Path) -> tuple[Path, str]:
    """The file of `root` pytest reads its settings from, and the settings in its syntax: the first that exists
    and holds pytest's section (pytest.ini: that exists), else pyproject.toml (written where it is not there)."""
    present = [(root / name, section, text) for name, section, text in CONFIG_FILES if (root / name).is_file()]
    read = next(((path, text) for path, section, text in present if section is None or
                 re.search(rf"^\s*\[{re.escape(section)}\]\s*$", path.read_text(errors="replace"), re.M)), None)
    return read or (root / "pyproject.toml", INI_TEXT)


def write_starter(folder: str | Path = ".") -> tuple[list[Path], str | None, Path]:
    """Write the starter files into `folder`: (the files written, the settings to add by hand when the file pytest
    reads them from exists already, else None, and that file). Refuses, writing nothing, when any of its files
    exists."""
    root = Path(folder)
    files = {root / name: text for name, text in TEMPLATES.items()}
    settings, text = pytest_settings_file(root)
    snippet = text if settings.exists() else None
    if snippet is None:
        files[settings] = text
    there = [str(path) for path in files if path.exists()]
    if there:
        raise AuditError(f"refusing to overwrite {', '.join(there)}: nothing was written (move them away, or run "
                         "wmaudit init in another folder)")
    written = []
    for path, body in files.items():
        if not publish_new(path, body.encode()):  # created meanwhile by someone else: left to them
            raise AuditError(f"refusing to overwrite {path}, created while writing; written so far: "
                             f"{', '.join(map(str, written)) or 'nothing'}")
        written.append(path)
    return written, snippet, settings
