"""Records name the shipped set `reference` and other sets relative to the working directory: no machine paths."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from toy_models import LabelOracle

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.summary import summary_json
from worldmodel_audit.evaluation import audit
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.present import report

ROOT = Path(__file__).resolve().parents[1]
ABSOLUTE = re.compile(r"(?<![\w.:/])/(?:root|home|tmp|work|usr|opt|var)/[\w.-]+")


def machine_paths(text: str, *roots: Path) -> list[str]:
    """Absolute paths of this machine in `text`: any of `roots`, or a path under a top-level system folder."""
    found = [str(r) for r in roots if str(r) in text]
    return found + ABSOLUTE.findall(text)


@pytest.fixture(scope="module")
def result() -> audit.AuditResult:
    aset = fmt.load(fmt.REFERENCE_SET, verify=False)
    model = LoadedModel(LabelOracle(), "tests/toy_models.py:LabelOracle", "oracle")
    return audit.evaluate(model, aset, score_audit_set(model, aset, None))


def test_the_shipped_set_is_called_reference_in_every_record(result: audit.AuditResult) -> None:
    doc = audit.report_json(result)
    assert doc["audit_set"]["path"] == "reference"
    assert summary_json(result.aset)["path"] == "reference"
    assert "on  reference  (split test" in audit.table_row(result)
    texts = [json.dumps(doc), json.dumps(summary_json(result.aset)), report.html_report(result, render=False)]
    for text in texts:
        assert machine_paths(text, ROOT, Path.home(), Path.cwd()) == []


def test_another_set_is_named_relative_to_the_working_directory(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    other = shutil.copytree(fmt.REFERENCE_SET, tmp_path / "sets" / "mine")
    assert fmt.load(other, verify=False).label == "sets/mine"
    assert fmt.set_label(Path("sets/mine")) == "sets/mine"
    assert fmt.set_label(fmt.REFERENCE_SET) == fmt.load("reference").label == "reference"


def test_committed_results_and_report_hold_no_machine_paths() -> None:
    files = [*sorted((ROOT / "benchmarks" / "results").glob("*.json")), ROOT / "docs" / "example-report.html"]
    for path in files:
        assert machine_paths(path.read_text(), ROOT) == [], path


def test_a_planted_machine_path_is_found() -> None:
    assert machine_paths(json.dumps({"path": "/work/main/src/x"}), ROOT) != []
    assert machine_paths(json.dumps({"path": "reference", "hash": np.float64(1).item()}), ROOT) == []
