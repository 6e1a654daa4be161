"""`wmaudit reproduce`: the run plan, the aggregation over seeds, the held-out statistics and the quick pipeline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from worldmodel_audit.cli import main
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import metrics
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.present import reproduce as rp


def test_plan_covers_every_model_regime_seed_and_the_heldout_runs() -> None:
    specs = rp.plan(seeds=5)
    assert len(specs) == 2 * 4 * 5 + 5 + 5  # the paper's table, the held-out runs, the planner-adversarial row
    assert {s.seed for s in specs if s.regime == "planner-adversarial"} == set(range(5))
    assert len({s.name for s in specs}) == len(specs)
    held = [s for s in specs if s.holdout_operators]
    assert {(s.model, s.regime) for s in held} == {("rssm-lite", "pairwise-rank")}
    assert all(set(s.holdout_operators) == set(rp.HELDOUT_OPERATORS) for s in held)
    assert specs[0].model == "rssm-lite"
    assert {s.steps for s in rp.plan(seeds=1, quick=True)} == {rp.QUICK_STEPS}


def _row(model: str, regime: str, seed: int, value: float) -> dict:
    return {"spec": {"model": model, "regime": regime, "seed": seed, "holdout_operators": []},
            **dict.fromkeys(rp.TABLE_KEYS, value)}


def test_table1_reports_mean_and_t_interval_over_seeds() -> None:
    rows = [_row("gru", "success-only", s, v) for s, v in enumerate([0.1, 0.2, 0.6])]
    rows.append(_row("rssm-lite", "pairwise-rank", 0, 0.5))
    table = rp.table1(rows)
    assert [(t["model"], t["regime"], t["seeds"]) for t in table] == [("gru", "success-only", 3),
                                                                    ("rssm-lite", "pairwise-rank", 1)]
    mean, ci = metrics.mean_ci95([0.1, 0.2, 0.6])
    assert table[0]["pfpr"] == {"mean": pytest.approx(mean), "ci95": pytest.approx(ci)}
    assert table[1]["gap"] == {"mean": 0.5, "ci95": 0.0}
    assert "| gru | success-only | 3 |" in rp.table1_markdown(table)


def test_operator_stats_count_raw_fsr_pfpr_and_paired_gap() -> None:
    ref = fmt.load(fmt.REFERENCE_SET, verify=False)
    scores = np.array([1.0 if b.role == "positive" else 0.7 for b in ref.branches])
    stats = rp.operator_stats(ref, scores, tau=0.8, operators=rp.HELDOUT_OPERATORS)
    expected = {op: sum(b.operator == op for u in ref.select(split="test") for b in u.negatives)
                for op in rp.HELDOUT_OPERATORS}
    assert {op: s["n"] for op, s in stats["per_operator"].items()} == expected
    assert all(v > 0 for v in expected.values())
    assert stats["overall"] == {"n": sum(expected.values()), "raw_fsr": 1.0, "pfpr": 0.0,
                                "gap": pytest.approx(0.3)}


@pytest.mark.slow
def test_reproduce_quick_end_to_end_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "repro"
    assert main(["reproduce", "--quick", "--workers", "1", "--out", str(out)]) == 0
    assert "held-out" in capsys.readouterr().out.lower()
    table = json.loads((out / "table1.json").read_text())["rows"]
    assert len(table) == 9
    for row in table:
        assert set(row) == {"model", "regime", "seeds", *rp.TABLE_KEYS}
        assert all(set(row[k]) == {"mean", "ci95"} and np.isfinite(row[k]["mean"]) for k in rp.TABLE_KEYS)
    held = json.loads((out / "heldout.json").read_text())
    assert set(held["per_operator"]) == set(rp.HELDOUT_OPERATORS)
    assert all(s["n"] > 0 for s in held["per_operator"].values())
    assert (out / "fig1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "table1.md").read_text().count("\n") == 11
    versus = json.loads((out / "planner_vs_audit.json").read_text())
    assert versus["runs"] == 9 and len(versus["rows"]) == len(rp.PLANNER_RUNS) * len(rp.CORRELATED)
    adversarial = json.loads((out / "runs" / "rssm-lite-planner-adversarial-s0.json").read_text())
    assert len(adversarial["mining"]["val_by_round"]) == adversarial["mining"]["rounds"] + 1
    # An interrupted reproduction resumes: only the missing run is trained again, and it comes out the same.
    runs = sorted((out / "runs").glob("*.json"))
    assert len(runs) == 10
    mtimes = {p.name: p.stat().st_mtime_ns for p in runs}
    victim = out / "runs" / "gru-pairwise-rank-s0.json"
    before = json.loads(victim.read_text())
    victim.unlink()
    assert main(["reproduce", "--quick", "--workers", "1", "--out", str(out)]) == 0
    changed = {p.name for p in sorted((out / "runs").glob("*.json")) if p.stat().st_mtime_ns != mtimes[p.name]}
    assert changed == {victim.name}
    after = json.loads(victim.read_text())
    timings = ("train_seconds", "planner_seconds")
    assert {k: v for k, v in after.items() if k not in timings} == {
        k: v for k, v in before.items() if k not in timings}
    resumed = json.loads((out / "table1.json").read_text())
    assert resumed["rows"] == table
    assert resumed["meta"]["runs_reused"] == 9
    assert set(resumed["meta"]["cost_seconds"]) == {"table", "heldout", rp.ADVERSARIAL_REGIME}


def test_each_parts_cost_is_its_runs_training_and_planner_seconds() -> None:
    table = _row("gru", "success-only", 0, 0.0) | {"train_seconds": 10.0, "planner_seconds": 5.0}
    held = _row("rssm-lite", "pairwise-rank", 0, 0.0) | {"train_seconds": 20.0}
    held["spec"] = held["spec"] | {"holdout_operators": ["open-lift"]}
    mined = _row("rssm-lite", rp.ADVERSARIAL_REGIME, 0, 0.0) | {"train_seconds": 100.0, "planner_seconds": 1.0}
    assert rp.cost_by_part([table, table, held, mined]) == {"table": 30.0, "heldout": 20.0,
                                                           rp.ADVERSARIAL_REGIME: 101.0}


def test_planner_vs_audit_correlates_exploit_rate_with_each_audit_figure_over_table_runs() -> None:
    rows = []
    for seed in range(6):
        row = _row("rssm-lite", "pairwise-rank", seed, 0.0) | {"pfpr": seed / 10, "pair_auc": 1 - seed / 10}
        row |= {"cem_warm_exploit": seed / 5, "cem_cold_exploit": 0.0}
        rows.append(row)
    rows.append({**rows[0], "spec": {**rows[0]["spec"], "holdout_operators": ["open-lift"]}, "pfpr": 9.0})
    versus = rp.planner_vs_audit(rows)
    assert versus["runs"] == 6  # held-out runs are not Table I runs
    by = {(r["start"], r["audit_figure"]): r for r in versus["rows"]}
    assert by[("warm", "pfpr")]["rho"] == pytest.approx(1.0) and by[("warm", "pair_auc")]["rho"] == pytest.approx(-1)
    assert by[("cold", "pfpr")]["rho"] is None  # a constant exploit rate orders nothing
    assert "| CEM warm | pfpr | +1.000 |" in rp.planner_vs_audit_markdown(versus)


def test_the_planner_columns_attack_the_training_starts_too(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def fake_attack(model, aset, planner, config, progress, units):
        calls.append((planner.name, config.start, config.split, {u.split for u in units}, len(units)))
        return []

    monkeypatch.setattr(rp, "attack", fake_attack)
    monkeypatch.setattr(rp, "summarize", lambda attempts, probabilities: {
        "metrics": {"exploit_rate": {"value": 0.25}, "realized_success": {"value": 0.75}}})
    model = LoadedModel(object(), "toy", None)
    cols = rp.planner_columns(model, fmt.load(fmt.REFERENCE_SET, verify=False), quick=True)
    assert calls == [("cem", "warm", "test", {"test"}, 2), ("cem", "cold", "test", {"test"}, 2),
                     ("cem", "warm", "train", {"train"}, 2)]
    assert set(cols) == set(rp.PLANNER_KEYS) and cols["cem_warm_train_exploit"] == 0.25
