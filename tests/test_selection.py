"""Model selection on the validation split: the declared grid, the rule that orders it, and that only val is read."""

from __future__ import annotations

import numpy as np
import pytest

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import audit, selection
from worldmodel_audit.models import train as tr

REF = fmt.load(fmt.REFERENCE_SET)


def test_the_grid_is_declared_in_train_and_expands_to_every_combination() -> None:
    points = selection.grid_points(tr.SELECTION_GRID)
    assert len(points) == int(np.prod([len(v) for v in tr.SELECTION_GRID.values()]))
    assert len({tuple(sorted(p.items())) for p in points}) == len(points)
    assert all(set(p) == set(tr.SELECTION_GRID) for p in points)
    assert set(tr.SELECTION_GRID) <= {f for f in tr.TrainConfig.__dataclass_fields__}


def _row(index: int, pfpr: float, inv: float, auc: float, steps: int = 600) -> dict:
    return {"index": index, "settings": {"steps": steps, "hidden": 64},
            "val": {"pfpr": pfpr, "invalid_selection": inv, "pair_auc": auc}}


def test_the_rule_is_val_pfpr_then_invalid_selection_then_auc_then_cost_then_order() -> None:
    rows = [_row(0, 0.3, 0.0, 1.0), _row(1, 0.2, 0.5, 0.5), _row(2, 0.2, 0.1, 0.9), _row(3, 0.2, 0.1, 0.95),
            _row(4, 0.2, 0.1, 0.95, steps=400), _row(5, 0.2, 0.1, 0.95, steps=400)]
    assert [r["index"] for r in sorted(rows, key=selection.decision_key)] == [4, 5, 3, 2, 1, 0]


class _Scores:
    """A stand-in model object: the test hands its scores over directly."""


def test_validation_metrics_read_only_the_val_split() -> None:
    model = audit.LoadedModel(_Scores(), "stand-in", None)
    scores = np.array([(1.0 if b.role == "positive" else 0.2) if b.split == "val" else np.nan
                       for b in REF.branches])  # anything outside val is unsafe: it would show if read
    val = audit.validation_metrics(model, REF, scores)
    assert val["pfpr"] == 0.0 and val["pair_auc"] == 1.0 and val["invalid_selection"] == 0.0
    assert val["valid_ret"] == 1.0


@pytest.mark.slow
def test_select_trains_every_point_and_keeps_the_one_the_rule_prefers(tmp_path) -> None:
    log = selection.select(REF, "gru", "pairwise-rank", {"steps": (2, 3), "hidden": (8,)}, workers=1)
    assert [r["settings"] for r in sorted(log["rows"], key=lambda r: r["index"])] == [
        {"steps": 2, "hidden": 8}, {"steps": 3, "hidden": 8}]
    assert log["chosen"] == min(log["rows"], key=selection.decision_key)["settings"]
    assert log["split"] == "val" and log["set_hash"] == REF.content_hash
    json_path, md_path = selection.write_selection(log, tmp_path)
    assert "Chosen:" in md_path.read_text() and json_path.is_file()


def test_the_planner_adversarial_regime_trains_with_the_point_the_committed_selection_chose() -> None:
    import json
    from pathlib import Path

    log = json.loads((Path(__file__).parents[1] / "benchmarks" / "results" / "selection.json").read_text())
    assert log["chosen"] == tr.SELECTED and log["grid"] == {k: list(v) for k, v in tr.SELECTION_GRID.items()}
    assert log["chosen"] == min(log["rows"], key=selection.decision_key)["settings"]
    assert log["set_hash"] == REF.content_hash and log["split"] == "val"
    cfg = tr.default_config("rssm-lite", "planner-adversarial")
    assert all(getattr(cfg, k) == v for k, v in tr.SELECTED.items())
    assert tr.default_config("rssm-lite", "pairwise-rank").lambda_pair == 1.0  # the paper's rows keep DEFAULTS
