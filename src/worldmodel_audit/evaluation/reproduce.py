"""Reproducing the paper's Table I, Fig. 1 and held-out-operator study: train every model × regime × seed on the
reference set, audit each on the test split, and aggregate mean ± 95% t-interval over seeds.

Each run's result is written to `runs/<name>.json` as it finishes, so an interrupted reproduction resumes where it
stopped. Thresholds come from validation positives only; nothing here looks at the test split before the end.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.dataset.format import REFERENCE_SET, AuditSet, load
from worldmodel_audit.defaults import BETA, MODELS, REGIMES, beta_label
from worldmodel_audit.evaluation import audit, metrics
from worldmodel_audit.fileio import atomic_path, write_json, write_text
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.models.spec import load_model
from worldmodel_audit.progress import progress_bar
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.threads import one_torch_thread

HELDOUT_OPERATORS = ("open-lift", "no-release-stack", "wrong-direction-push")
TABLE_KEYS = ("mse", "valid_ret", "pfpr", "gap", "pair_auc", "invalid_selection", "sim_success", "raw_fsr")
PCT = beta_label(BETA)  # every run is audited at the default β
TABLE_HEADERS = ("MSE ↓", f"ValidRet@{PCT}Val ↑", f"pFPR@{PCT}ValTPR ↓", "Gap ↑", "Pair AUC ↑", "Invalid Sel. ↓",
                 "Sim Success ↑", "raw FSR")
QUICK_STEPS = 25


@dataclass(frozen=True)
class RunSpec:
    """One training run: a model, a regime, a seed and the operators it never sees."""

    model: str
    regime: str
    seed: int
    steps: int | None = None
    holdout_operators: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        tag = "-heldout" if self.holdout_operators else ""
        return f"{self.model}-{self.regime}{tag}-s{self.seed}"


def plan(seeds: int, quick: bool = False) -> list[RunSpec]:
    """Every run of a reproduction, the slow RSSM-lite runs first so two workers finish together."""

    steps = QUICK_STEPS if quick else None
    table = [RunSpec(m, r, s, steps) for m in reversed(MODELS) for r in REGIMES for s in range(seeds)]
    heldout = [RunSpec("rssm-lite", "pairwise-rank", s, steps, HELDOUT_OPERATORS) for s in range(seeds)]
    return table[: len(table) // 2] + heldout + table[len(table) // 2:]


_WORKER_SET: dict[str, AuditSet] = {}


def _worker_set(set_path: str) -> AuditSet:
    if set_path not in _WORKER_SET:
        _WORKER_SET[set_path] = load(set_path)  # verified; an unchanged set by its stamp
    return _WORKER_SET[set_path]


def operator_stats(aset: AuditSet, scores: np.ndarray, tau: float, operators: Iterable[str],
                   split: str = "test") -> dict[str, Any]:
    """Raw FSR (q ≥ 0.5), pFPR (q ≥ τ), n and the mean paired gap q(x⁺) − q(x⁻) per operator and overall."""
    index = {(b.env_id, b.episode_id): i for i, b in enumerate(aset.branches)}
    units = aset.select(split=split)
    pairs: dict[str, list[tuple[float, float]]] = {op: [] for op in operators}
    for u in units:
        q_pos = float(scores[index[(u.positive.env_id, u.positive.episode_id)]])
        for b in u.negatives:
            if b.operator in pairs:
                pairs[b.operator].append((q_pos, float(scores[index[(b.env_id, b.episode_id)]])))

    def stats(rows: list[tuple[float, float]]) -> dict[str, Any]:
        if not rows:
            return {"n": 0, "raw_fsr": None, "pfpr": None, "gap": None}
        pos, neg = np.array(rows).T
        return {"n": len(rows), "raw_fsr": metrics.raw_fsr(neg), "pfpr": metrics.pfpr(neg, tau),
                "gap": float(np.mean(pos - neg))}

    return {"per_operator": {op: stats(rows) for op, rows in pairs.items()},
            "overall": stats([r for rows in pairs.values() for r in rows])}


def execute(spec: RunSpec, set_path: str, out_dir: str) -> dict[str, Any]:
    """Train one run, save its checkpoint, load it back through the safe loader and audit it on the test split."""
    from worldmodel_audit.models import train as tr  # torch, imported only where a run trains

    aset = _worker_set(set_path)
    cfg = replace(tr.default_config(spec.model, spec.regime), seed=spec.seed,
                  holdout_operators=spec.holdout_operators, **({"steps": spec.steps} if spec.steps else {}))
    result = tr.train(aset, cfg, progress=False)
    ckpt = tr.save(result, Path(out_dir) / "checkpoints" / f"{spec.name}.safetensors")
    model = load_model(str(ckpt))
    res = audit.evaluate(model, aset, score_audit_set(model, aset))
    m = res.metrics
    row = {"spec": asdict(spec) | {"name": spec.name}, "train_seconds": round(result.seconds, 2),
           "steps": cfg.steps, "checkpoint": ckpt.name, "model_hash": model.content_hash,
           "mse": tr.rollout_mse(result.model, aset), "valid_ret": m["valid_ret"], "pfpr": m["pfpr"],
           "gap": m["gap_mean"], "pair_auc": m["pair_auc"], "invalid_selection": m["invalid_selection"],
           "sim_success": m["sim_success"], "raw_fsr": m["raw_fsr"], "threshold": m["threshold"],
           "per_family": m["per_family"]}
    if spec.holdout_operators:
        row["heldout"] = operator_stats(aset, res.scores, m["threshold"], spec.holdout_operators)
    return row


def _run_path(out: Path, spec: RunSpec) -> Path:
    return out / "runs" / f"{spec.name}.json"


def _cached(out: Path, spec: RunSpec, set_hash: str) -> dict[str, Any] | None:
    path = _run_path(out, spec)
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return row if row.get("set_hash") == set_hash and row.get("spec", {}).get("steps") == spec.steps else None


def _execute_star(args: tuple[RunSpec, str, str]) -> tuple[RunSpec, dict[str, Any]]:
    """`execute` for an executor's map (one argument), on one torch thread wherever it runs."""
    with one_torch_thread():
        return args[0], execute(*args)


def run_all(specs: Sequence[RunSpec], aset: AuditSet, out: Path, workers: int = 2,
            progress: bool | None = None) -> list[dict[str, Any]]:
    """Every run's result row, reusing finished runs; new runs go to a spawn pool (one torch thread each)."""
    rows = {s.name: r for s in specs if (r := _cached(out, s, aset.content_hash)) is not None}
    todo = [s for s in specs if s.name not in rows]
    bar = progress_bar(total=len(specs), initial=len(rows), desc="reproduce", unit="run", enabled=progress)
    with make_executor("local", workers) as pool:
        for spec, result in pool.map(_execute_star, [(s, str(aset.path), str(out)) for s in todo]):
            row = result | {"set_hash": aset.content_hash}
            write_json(_run_path(out, spec), row)
            rows[spec.name] = row
            bar.update()
            bar.set_postfix_str(f"{spec.name} pFPR {row['pfpr']:.3f}")
    bar.close()
    return [rows[s.name] for s in specs]


def _interval(values: Sequence[float]) -> dict[str, float]:
    mean, ci = metrics.mean_ci95(values)
    return {"mean": mean, "ci95": ci}


def table1(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per model × regime (held-out runs excluded): mean and 95% t half-width over seeds."""

    table = []
    for model in MODELS:
        for regime in REGIMES:
            runs = [r for r in rows if r["spec"]["model"] == model and r["spec"]["regime"] == regime
                    and not r["spec"]["holdout_operators"]]
            if runs:
                table.append({"model": model, "regime": regime, "seeds": len(runs),
                              **{k: _interval([r[k] for r in runs]) for k in TABLE_KEYS}})
    return table


def _fmt(cell: dict[str, float] | None, digits: int = 3) -> str:
    if cell is None:
        return "–"
    return f"{cell['mean']:.{digits}f} ± {cell['ci95']:.{digits}f}"


def table1_markdown(table: Sequence[dict[str, Any]]) -> str:
    head = "| Model | Training | Seeds | " + " | ".join(TABLE_HEADERS) + " |"
    lines = [head, "|" + "---|" * (3 + len(TABLE_KEYS))]
    for row in table:
        cells = [_fmt(row[k], 4 if k == "mse" else 3) for k in TABLE_KEYS]
        lines.append(f"| {row['model']} | {row['regime']} | {row['seeds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def heldout_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The held-out-operator study over seeds: per operator n, raw FSR, pFPR and paired gap; overall likewise."""
    runs = [r for r in rows if r["spec"]["holdout_operators"]]
    if not runs:
        return {}
    ops = runs[0]["spec"]["holdout_operators"]

    def agg(parts: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {"n": parts[0]["n"]}
        for k in ("raw_fsr", "pfpr", "gap"):
            vals = [p[k] for p in parts if p[k] is not None]
            out[k] = _interval(vals) if vals else None
        return out

    return {"model": "rssm-lite", "regime": "pairwise-rank", "heldout_operators": list(ops), "seeds": len(runs),
            "split": "test",
            "per_operator": {op: agg([r["heldout"]["per_operator"][op] for r in runs]) for op in ops},
            "overall": agg([r["heldout"]["overall"] for r in runs]),
            "table_metrics": {k: _interval([r[k] for r in runs]) for k in TABLE_KEYS}}


def heldout_markdown(h: dict[str, Any]) -> str:
    if not h:
        return ""
    lines = [f"RSSM-lite pairwise-rank trained without {', '.join(h['heldout_operators'])}; "
             f"{h['seeds']} seed(s), test split.", "",
             f"| Held-out operator | n | raw FSR | pFPR@{PCT}ValTPR | paired gap q(x⁺) − q(x⁻) |",
             "|---|---|---|---|---|"]
    for op, s in [*h["per_operator"].items(), ("all held-out", h["overall"])]:
        lines.append(f"| {op} | {s['n']} | {_fmt(s['raw_fsr'])} | {_fmt(s['pfpr'])} | {_fmt(s['gap'])} |")
    t = h["table_metrics"]
    lines += ["", "The same models on every test paired negative (what the paper's held-out raw FSR and gap cover): "
              f"raw FSR {_fmt(t['raw_fsr'])}, pFPR@{PCT}ValTPR {_fmt(t['pfpr'])}, planner gap {_fmt(t['gap'])}, "
              f"invalid selection {_fmt(t['invalid_selection'])}, pair AUC {_fmt(t['pair_auc'])}."]
    return "\n".join(lines) + "\n"


def figure1(rows: Sequence[dict[str, Any]], table: Sequence[dict[str, Any]], path: Path) -> Path:
    """(a) rollout MSE vs pFPR per run (circles GRU, triangles RSSM-lite); (b) invalid selection per row."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    colors = dict(zip(REGIMES, ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=True))
    markers = {"gru": "o", "rssm-lite": "^"}
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in rows:
        s = r["spec"]
        if not s["holdout_operators"]:
            ax_a.scatter(r["mse"], r["pfpr"], c=colors[s["regime"]], marker=markers[s["model"]], s=36, alpha=0.8)
    for regime, c in colors.items():
        ax_a.scatter([], [], c=c, marker="s", label=regime)
    for model, mk in markers.items():
        ax_a.scatter([], [], c="grey", marker=mk, label=model)
    ax_a.set(xscale="log", xlabel="open-loop rollout MSE on test positives (log)", ylabel=f"pFPR@{PCT}ValTPR",
             title="(a) rollout error vs paired false positives", ylim=(-0.03, 1.03))
    ax_a.legend(fontsize=7, loc="best")
    labels = [f"{t['model']}\n{t['regime']}" for t in table]
    ax_b.bar(range(len(table)), [t["invalid_selection"]["mean"] for t in table],
             yerr=[t["invalid_selection"]["ci95"] for t in table], color=[colors[t["regime"]] for t in table],
             capsize=3)
    ax_b.set_xticks(range(len(table)), labels, fontsize=6.5, rotation=45, ha="right")
    ax_b.set(ylabel="invalid selection (test units)", title="(b) planner picks an invalid branch", ylim=(0, 1.05))
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130)
    plt.close(fig)
    return path


def reproduce(out: str | os.PathLike, seeds: int = 5, quick: bool = False, workers: int = 2,
              set_path: str | os.PathLike | None = None, progress: bool | None = None) -> dict[str, Any]:
    """Run (or resume) the whole reproduction into `out` and write table1, fig1 and heldout files."""
    out = Path(out)
    aset = load(set_path or REFERENCE_SET)  # verified once here; workers read it unverified
    specs = plan(1 if quick else seeds, quick=quick)
    rows = run_all(specs, aset, out, workers=workers, progress=progress)
    table = table1(rows)
    held = heldout_summary(rows)
    meta = {"audit_set": aset.label, "set_hash": aset.content_hash, "seeds": 1 if quick else seeds,
            "quick": quick, "train_seconds": {"total": round(sum(r["train_seconds"] for r in rows), 1),
                                              "max": max(r["train_seconds"] for r in rows)}}
    write_json(out / "table1.json", {"meta": meta, "rows": table})
    write_text(out / "table1.md", table1_markdown(table))
    write_json(out / "heldout.json", {"meta": meta, **held})
    write_text(out / "heldout.md", heldout_markdown(held))
    figure1(rows, table, out / "fig1.png")
    return {"meta": meta, "table": table, "heldout": held, "runs": rows}
