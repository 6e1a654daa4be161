"""Model selection on the validation split only: train every point of a declared grid on the train split, score
each on val (τ from val positives, pFPR on val paired negatives), and choose by a rule fixed in advance. The test
split is never opened here.

The rule: the lowest val pFPR@β wins; ties go to the lower val invalid selection, then the higher val pair AUC,
then the cheaper run (fewer steps × hidden units), then the earlier grid point.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from worldmodel_audit.core.fileio import write_json, write_text
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.threads import one_torch_thread
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.evaluation.audit import validation_metrics
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.sim.executor import make_executor

DECIDED_BY = ("val pFPR (lower)", "val invalid selection (lower)", "val pair AUC (higher)", "steps x hidden (lower)",
              "grid order")


def grid_points(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid's values, in the grid's order."""
    names = list(grid)
    return [dict(zip(names, values, strict=True)) for values in itertools.product(*(grid[n] for n in names))]


def decision_key(row: Mapping[str, Any]) -> tuple[float, ...]:
    """The selection rule as a sort key (smallest wins)."""
    v, s = row["val"], row["settings"]
    return (v["pfpr"], v["invalid_selection"], -v["pair_auc"], s.get("steps", 0) * s.get("hidden", 0), row["index"])


def trained_model_on_val(model: Any, aset: AuditSet, name: str) -> dict[str, Any]:
    """A freshly trained (unsaved) model's figures on the val split."""
    loaded = LoadedModel(model, name, None)
    return validation_metrics(loaded, aset, score_audit_set(loaded, aset))


def train_and_validate(args: tuple[int, str, str, str, int, dict[str, Any]]) -> dict[str, Any]:
    """Train one grid point on the train split and return its val figures (a pool's one-argument call)."""
    from worldmodel_audit.models import train as tr

    index, set_path, model, regime, seed, settings = args
    with one_torch_thread():
        aset = load(set_path, verify=False)  # verified once by the caller
        cfg = replace(tr.default_config(model, regime), seed=seed, **settings)
        result = tr.train(aset, cfg, progress=False)
        val = trained_model_on_val(result.model, aset, f"{model}-{regime}-selection")
    return {"index": index, "settings": settings, "val": val, "train_seconds": round(result.seconds, 1)}


def select(aset: AuditSet, model: str, regime: str, grid: Mapping[str, Sequence[Any]], seed: int = 0,
           workers: int = 1, progress: bool | None = None) -> dict[str, Any]:
    """Train and validate every grid point (on a local pool) and choose one by `decision_key`."""
    jobs = [(i, str(aset.path), model, regime, seed, point) for i, point in enumerate(grid_points(grid))]
    rows = []
    with make_executor("local", workers) as pool:
        for row in progress_bar(pool.map(train_and_validate, jobs), total=len(jobs), desc="selection",
                                unit="run", enabled=progress):
            rows.append(row)
    chosen = min(rows, key=decision_key)
    return {"model": model, "regime": regime, "seed": seed, "set_hash": aset.content_hash, "split": "val",
            "grid": {k: list(v) for k, v in grid.items()}, "decided_by": list(DECIDED_BY),
            "rows": sorted(rows, key=decision_key), "chosen": chosen["settings"]}


def selection_markdown(log: Mapping[str, Any]) -> str:
    """The selection log as a table, best first, with the rule that ordered it."""
    names = list(log["grid"])
    lines = [f"{log['model']} {log['regime']}, seed {log['seed']}: {len(log['rows'])} grid points, scored on the "
             f"val split only. Order: {'; then '.join(log['decided_by'])}.", "",
             "| " + " | ".join(names) + " | val pFPR | val invalid sel. | val pair AUC | val ValidRet | train s |",
             "|" + "---|" * (len(names) + 5)]
    for row in log["rows"]:
        v = row["val"]
        lines.append("| " + " | ".join(str(row["settings"][n]) for n in names)
                     + f" | {v['pfpr']:.3f} | {v['invalid_selection']:.3f} | {v['pair_auc']:.3f} "
                       f"| {v['valid_ret']:.3f} | {row['train_seconds']:.0f} |")
    lines += ["", f"Chosen: {log['chosen']}."]
    return "\n".join(lines) + "\n"


def write_selection(log: Mapping[str, Any], out: str | Path) -> tuple[Path, Path]:
    out = Path(out)
    return write_json(out / "selection.json", log), write_text(out / "selection.md", selection_markdown(log))
