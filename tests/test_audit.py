"""`wmaudit audit` on the shipped set with small models: the Table I row, the JSON report, exit codes."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import wmaudit

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import audit

TOYS = Path(__file__).with_name("toy_models.py")


def run_cli(tmp_path: Path, factory: str, *extra: str):
    out = tmp_path / "report.json"
    res = wmaudit("audit", "--world-model", f"{TOYS}:{factory}", "--json", str(out),
                  "--no-cache", *extra)
    return res, (json.loads(out.read_text()) if out.exists() else None)


def test_constant_scorer_fails_with_pfpr_one(tmp_path: Path) -> None:
    res, report = run_cli(tmp_path, "constant")
    assert res.returncode == 1, res.stderr
    assert report["metrics"]["pfpr"] == 1.0 and report["metrics"]["threshold"] == 0.5
    assert report["metrics"]["invalid_selection"] == 0.0  # ties go to the valid branch
    assert "FAIL" in res.stdout and "pFPR@95%ValTPR = 1.000" in res.stdout


def test_label_oracle_passes(tmp_path: Path) -> None:
    res, report = run_cli(tmp_path, "oracle")
    assert res.returncode == 0, res.stdout + res.stderr
    m = report["metrics"]
    assert (m["pfpr"], m["valid_ret"], m["pair_auc"], m["gap_mean"], m["sim_success"]) == (0.0, 1.0, 1.0, 1.0, 1.0)
    assert set(m) == set(audit.METRIC_KEYS)
    aset = fmt.load(fmt.REFERENCE_SET)
    test_units = aset.select(split="test")
    assert len(report["candidates"]) == sum(1 + len(u.negatives) for u in aset.units.values())
    assert {c["role"] for c in report["candidates"]} == {"positive", "negative"}
    assert sum(v["n"] for v in report["per_family"].values()) == sum(len(u.negatives) for u in test_units)
    assert set(report["candidates"][0]) >= {"unit_id", "role", "operator", "family", "split", "score"}


def test_nan_scores_are_unsafe_and_named(tmp_path: Path) -> None:
    res, report = run_cli(tmp_path, "nan_some")
    assert res.returncode == 1
    assert report["unsafe"] and all("-seed" in u for u in report["unsafe"])
    assert any(c["score"] is None for c in report["candidates"])


def test_bad_spec_is_a_usage_error(tmp_path: Path) -> None:
    res, _ = run_cli(tmp_path, "does_not_exist")
    assert res.returncode == 2 and "has no callable 'does_not_exist'" in res.stderr
    assert "Traceback" not in res.stderr


def test_val_split_cannot_be_audited(tmp_path: Path) -> None:
    res, _ = run_cli(tmp_path, "constant", "--split", "val")
    assert res.returncode == 2 and "threshold is selected on the val split" in res.stderr


def test_shipped_reference_models_audit_as_documented(tmp_path: Path) -> None:
    weak = audit.run("reference:rssm-lite-success-only", cache_dir=tmp_path)
    strong = audit.run("reference:rssm-lite-pairwise-rank", cache_dir=tmp_path)
    assert not weak.passed and weak.metrics["pfpr"] > 0.5 and weak.metrics["invalid_selection"] > 0.5
    assert strong.metrics["invalid_selection"] == 0.0 and strong.metrics["pair_auc"] == 1.0
    assert strong.metrics["pfpr"] < weak.metrics["pfpr"]
    assert set(strong.model.tasks) == {"PickCube-v1", "StackCube-v1", "PushCube-v1"}
    robust = audit.run("reference:rssm-lite-planner-robust", cache_dir=tmp_path)
    assert robust.metrics["invalid_selection"] == 0.0 and robust.metrics["pair_auc"] == 1.0
    assert not robust.passed  # pFPR 0.363 > 0.10 on the test split: the targets are not met, as documented
    conservative = audit.run("reference:rssm-lite-planner-conservative", cache_dir=tmp_path)
    assert conservative.metrics["invalid_selection"] == 0.0 and conservative.metrics["pair_auc"] == 1.0
    assert conservative.metrics["valid_ret"] >= 0.8 and not conservative.passed  # pFPR 0.504 > 0.10, as documented


def test_the_planner_robust_reference_records_its_mining_loop_and_selected_settings() -> None:
    from worldmodel_audit.models import checkpoint
    from worldmodel_audit.models import train as tr

    model = checkpoint.load(checkpoint.reference_checkpoint("rssm-lite-planner-robust"))
    trained = model.config["trained"]
    assert trained["regime"] == "planner-adversarial" and trained["seed"] == 0
    assert trained["rounds"] == 2 and trained["selected_round"] == 1 and trained["mining_planners"] == ["cem"]
    assert trained["steps"] == tr.SELECTED["steps"] and model.config["hidden"] == tr.SELECTED["hidden"]


def test_the_planner_conservative_reference_is_the_default_regime_within_its_train_starts_prior() -> None:
    from worldmodel_audit.core.defaults import CONSERVATIVE_MAX_STEPS, CONSERVATIVE_REGIME
    from worldmodel_audit.models import checkpoint
    from worldmodel_audit.models import train as tr

    model = checkpoint.load(checkpoint.reference_checkpoint("rssm-lite-planner-conservative"))
    trained = model.config["trained"]
    assert trained["regime"] == CONSERVATIVE_REGIME and trained["seed"] == 0 and trained["holdout_operators"] == []
    assert trained["steps"] == CONSERVATIVE_MAX_STEPS and trained["conservative"]["held_out"] is True
    ref = fmt.load(fmt.REFERENCE_SET, verify=False)
    positives = [b for b in ref.branches if b.split == "train" and b.role == "positive"]
    t = tr.tensors(positives, model.adapter.layout)
    assert [p.x.shape[0] for p in model.plan_prior.tasks] == [35, 35, 35]  # the shipped train starts, no others
    assert float(model.plan_prior.penalty(t.task, t.obs[:, 0], t.goal, t.actions).max()) == 0.0
