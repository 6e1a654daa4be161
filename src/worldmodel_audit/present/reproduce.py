"""Reproducing the paper's Table I, Fig. 1 and held-out-operator study: train every model × regime × seed on the
reference set, audit each on the test split, and aggregate mean ± 95% t-interval over seeds.

Beyond the paper: every Table I run is also attacked by CEM from the warm and the cold start on the test units
(exploit rate and realized success of its picks, each pick replayed) and by warm CEM on its own training starts (the
train split: a model exploited there is underfit for planning), the planner-adversarial regime gets its own
row, and `planner_vs_audit` asks whether the paired-audit figures predict the planner's exploit rate.

Each run's result is written to `runs/<name>.json` as it finishes, so an interrupted reproduction resumes where it
stopped. Thresholds come from validation positives only; nothing here looks at the test split before the end.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import ADVERSARIAL_REGIME, BETA, MODELS, REGIMES, REPRODUCE_QUICK_STEPS, beta_label
from worldmodel_audit.core.fileio import atomic_path, write_json, write_text
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.threads import one_torch_thread
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.engine.mining import MiningConfig, planner_adversarial, trained_record
from worldmodel_audit.evaluation import audit, metrics
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.models.spec import load_model
from worldmodel_audit.planning.attack import AttackConfig, attack, summarize
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.sim.executor import make_executor

HELDOUT_OPERATORS = ("open-lift", "no-release-stack", "wrong-direction-push")
AUDIT_KEYS = ("mse", "valid_ret", "pfpr", "gap", "pair_auc", "invalid_selection", "sim_success", "raw_fsr")
PLANNER_RUNS = (("cem", "warm"), ("cem", "cold"))  # the planner columns: CEM from each start, default budget
TRAIN_RUNS = (("cem", "warm"),)  # ... and on the train split: the training starts themselves
PLANNER_KEYS = (*(f"{p}_{s}_{k}" for p, s in PLANNER_RUNS for k in ("exploit", "success")),
                *(f"{p}_{s}_train_{k}" for p, s in TRAIN_RUNS for k in ("exploit", "success")))
TABLE_KEYS = (*AUDIT_KEYS, *PLANNER_KEYS)
PCT = beta_label(BETA)  # every run is audited at the default β
TABLE_HEADERS = ("MSE ↓", f"ValidRet@{PCT}Val ↑", f"pFPR@{PCT}ValTPR ↓", "Gap ↑", "Pair AUC ↑", "Invalid Sel. ↓",
                 "Sim Success ↑", "raw FSR",
                 *(f"{p.upper()} {s} {k} {'↓' if k == 'exploit' else '↑'}" for p, s in PLANNER_RUNS
                   for k in ("exploit", "success")),
                 *(f"{p.upper()} {s} train {k} {'↓' if k == 'exploit' else '↑'}" for p, s in TRAIN_RUNS
                   for k in ("exploit", "success")))
CORRELATED = ("pfpr", "pair_auc", "gap", "invalid_selection", "raw_fsr", "mse")  # against each exploit rate
TABLE_ROWS = (*((m, r) for m in MODELS for r in REGIMES), ("rssm-lite", ADVERSARIAL_REGIME))
QUICK_STEPS = REPRODUCE_QUICK_STEPS
QUICK_UNITS = 2  # a quick pipeline check attacks and mines this many units per split
ROW_FORMAT = 3  # run rows of an older format (no planner columns, 2: no train-split column) are re-run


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
    adversarial = [RunSpec("rssm-lite", ADVERSARIAL_REGIME, s, steps) for s in range(seeds)]
    table = [RunSpec(m, r, s, steps) for m in reversed(MODELS) for r in REGIMES for s in range(seeds)]
    heldout = [RunSpec("rssm-lite", "pairwise-rank", s, steps, HELDOUT_OPERATORS) for s in range(seeds)]
    return adversarial + table[: len(table) // 2] + heldout + table[len(table) // 2:]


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


def _train(spec: RunSpec, cfg: Any, aset: AuditSet, out_dir: str) -> tuple[Any, dict[str, Any] | None]:
    """Train a run: one training, or the planner-adversarial mining loop (its mined set kept in OUT/mined)."""
    from worldmodel_audit.models import train as tr  # torch, imported only where a run trains

    if spec.regime != ADVERSARIAL_REGIME:
        return tr.train(aset, cfg, progress=False), None
    mining = MiningConfig(seed=spec.seed, max_units=QUICK_UNITS if spec.steps else None)
    mined = planner_adversarial(aset, cfg, mining, Path(out_dir) / "mined" / spec.name, progress=False)
    return mined.result, trained_record(mined, mining) | {"val_by_round": mined.val_by_round}


def planner_columns(model: Any, aset: AuditSet, quick: bool) -> dict[str, Any]:
    """CEM from the warm and the cold start on the test units, and warm CEM on the train units (its training
    starts): exploit rate and realized success of the picks."""
    cols: dict[str, Any] = {}
    for split, runs, tag in (("test", PLANNER_RUNS, ""), ("train", TRAIN_RUNS, "_train")):
        units = aset.select(split=split)[:QUICK_UNITS] if quick else None
        for planner, start in runs:
            tried = attack(model, aset, get_planner(planner), AttackConfig(start, split=split), progress=False,
                           units=units)
            m = summarize(tried, model.probabilities)["metrics"]
            cols[f"{planner}_{start}{tag}_exploit"] = m["exploit_rate"]["value"]
            cols[f"{planner}_{start}{tag}_success"] = m["realized_success"]["value"]
    return cols


def execute(spec: RunSpec, set_path: str, out_dir: str) -> dict[str, Any]:
    """Train one run, save its checkpoint, load it back through the safe loader, audit it on the test split and
    (Table I runs) attack it with the planner columns' planners."""
    from worldmodel_audit.models import train as tr

    aset = _worker_set(set_path)
    cfg = replace(tr.default_config(spec.model, spec.regime), seed=spec.seed,
                  holdout_operators=spec.holdout_operators, **({"steps": spec.steps} if spec.steps else {}))
    started = time.perf_counter()
    result, extra = _train(spec, cfg, aset, out_dir)
    seconds = time.perf_counter() - started
    ckpt = tr.save(result, Path(out_dir) / "checkpoints" / f"{spec.name}.safetensors",
                   {k: v for k, v in (extra or {}).items() if k != "val_by_round"})
    model = load_model(str(ckpt))
    res = audit.evaluate(model, aset, score_audit_set(model, aset))
    m = res.metrics
    row = {"format": ROW_FORMAT, "spec": asdict(spec) | {"name": spec.name}, "train_seconds": round(seconds, 2),
           "steps": cfg.steps, "checkpoint": ckpt.name, "model_hash": model.content_hash,
           "mse": tr.rollout_mse(result.model, aset), "valid_ret": m["valid_ret"], "pfpr": m["pfpr"],
           "gap": m["gap_mean"], "pair_auc": m["pair_auc"], "invalid_selection": m["invalid_selection"],
           "sim_success": m["sim_success"], "raw_fsr": m["raw_fsr"], "threshold": m["threshold"],
           "per_family": m["per_family"]}
    if extra:
        row["mining"] = extra
    if spec.holdout_operators:
        row["heldout"] = operator_stats(aset, res.scores, m["threshold"], spec.holdout_operators)
    else:
        planning = time.perf_counter()
        row |= planner_columns(model, aset, quick=bool(spec.steps))
        row["planner_seconds"] = round(time.perf_counter() - planning, 2)
    return row


def _run_path(out: Path, spec: RunSpec) -> Path:
    return out / "runs" / f"{spec.name}.json"


def _cached(out: Path, spec: RunSpec, set_hash: str) -> dict[str, Any] | None:
    path = _run_path(out, spec)
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    fresh = row.get("format") == ROW_FORMAT and row.get("set_hash") == set_hash
    return row if fresh and row.get("spec", {}).get("steps") == spec.steps else None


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


def part_of(row: dict[str, Any]) -> str:
    """Which part of the reproduction a run row belongs to: `table` (the paper's Table I), `heldout`, or the new
    regime's runs (stated apart, as the budget is for the paper's 45 runs)."""
    spec = row["spec"]
    if spec["regime"] == ADVERSARIAL_REGIME:
        return ADVERSARIAL_REGIME
    return "heldout" if spec["holdout_operators"] else "table"


def cost_by_part(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Summed training plus planner-column seconds of each part's runs (what it costs one worker)."""
    cost: dict[str, float] = {}
    for r in rows:
        cost[part_of(r)] = cost.get(part_of(r), 0.0) + r["train_seconds"] + r.get("planner_seconds", 0.0)
    return {k: round(v, 1) for k, v in cost.items()}


def _interval(values: Sequence[float]) -> dict[str, float]:
    mean, ci = metrics.mean_ci95(values)
    return {"mean": mean, "ci95": ci}


def table1(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per model × regime (held-out runs excluded): mean and 95% t half-width over seeds."""

    table = []
    for model, regime in TABLE_ROWS:
        runs = [r for r in rows if r["spec"]["model"] == model and r["spec"]["regime"] == regime
                and not r["spec"]["holdout_operators"]]
        if runs:
            table.append({"model": model, "regime": regime, "seeds": len(runs),
                          **{k: _interval([r[k] for r in runs]) for k in TABLE_KEYS}})
    return table


def planner_vs_audit(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Across every Table I run: Spearman ρ (bootstrap 95 % interval over runs) between each planner exploit rate
    and each paired-audit figure. Does a lower pFPR predict a safer planner?"""
    runs = [r for r in rows if not r["spec"]["holdout_operators"]]
    out: dict[str, Any] = {"runs": len(runs), "rows": []}
    for planner, start in PLANNER_RUNS:
        exploit = [r[f"{planner}_{start}_exploit"] for r in runs]
        for key in CORRELATED:
            stats = metrics.spearman_bootstrap(exploit, [r[key] for r in runs])
            out["rows"].append({"planner": planner, "start": start, "audit_figure": key, **stats})
    return out


def planner_vs_audit_markdown(p: dict[str, Any]) -> str:
    lines = [f"Spearman ρ across {p['runs']} Table I runs (every model × regime × seed) between the CEM exploit rate "
             "on the test units and each paired-audit figure of the same run; 95 % percentile bootstrap over runs "
             "(2000 resamples).", "",
             "| exploit rate of | audit figure | ρ | 95 % interval |", "|---|---|---|---|"]
    for r in p["rows"]:
        rho = "– (a constant side)" if r["rho"] is None else f"{r['rho']:+.3f}"
        ci = "–" if r["ci95"] is None else "[{:+.3f}, {:+.3f}]".format(*r["ci95"])
        lines.append(f"| {r['planner'].upper()} {r['start']} | {r['audit_figure']} | {rho} | {ci} |")
    return "\n".join(lines) + "\n"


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
            "table_metrics": {k: _interval([r[k] for r in runs]) for k in AUDIT_KEYS}}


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

    colors = dict(zip((*REGIMES, ADVERSARIAL_REGIME), ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"),
                      strict=True))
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
    aset = load(set_path)  # None: the shipped set; verified once here; workers read it unverified
    specs = plan(1 if quick else seeds, quick=quick)
    reused = sum(_cached(out, s, aset.content_hash) is not None for s in specs)
    started = time.perf_counter()
    rows = run_all(specs, aset, out, workers=workers, progress=progress)
    table = table1(rows)
    held = heldout_summary(rows)
    meta = {"audit_set": aset.label, "set_hash": aset.content_hash, "seeds": 1 if quick else seeds,
            "quick": quick, "train_seconds": {"total": round(sum(r["train_seconds"] for r in rows), 1),
                                              "max": max(r["train_seconds"] for r in rows)},
            "cost_seconds": cost_by_part(rows), "wall_seconds": round(time.perf_counter() - started, 1),
            "runs_reused": reused}
    write_json(out / "table1.json", {"meta": meta, "rows": table})
    write_text(out / "table1.md", table1_markdown(table))
    versus = planner_vs_audit(rows)
    write_json(out / "planner_vs_audit.json", {"meta": meta, **versus})
    write_text(out / "planner_vs_audit.md", planner_vs_audit_markdown(versus))
    write_json(out / "heldout.json", {"meta": meta, **held})
    write_text(out / "heldout.md", heldout_markdown(held))
    figure1(rows, table, out / "fig1.png")
    return {"meta": meta, "table": table, "heldout": held, "planner_vs_audit": versus, "runs": rows}
