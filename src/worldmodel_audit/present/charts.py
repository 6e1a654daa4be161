"""The report's figures: matplotlib charts and images as inline PNG data URIs (matplotlib and PIL imported on use)."""

from __future__ import annotations

import base64
import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import beta_label
from worldmodel_audit.evaluation.audit import AuditResult

VALID_COLOR, INVALID_COLOR = "#2b8a3e", "#c92a2a"


def png(fig: Any) -> str:
    """A matplotlib figure as a PNG data URI (the figure is closed)."""
    from matplotlib import pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def image_png(image: np.ndarray) -> str:
    """An RGB image as a PNG data URI."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def _split_scores(result: AuditResult) -> tuple[np.ndarray, np.ndarray]:
    units = result.units
    pos = np.array([result.score_of(u.positive) for u in units])
    neg = np.array([result.score_of(b) for u in units for b in u.negatives])
    return pos, neg


def score_histogram(result: AuditResult) -> str:
    plt = pyplot()
    pos, neg = _split_scores(result)
    tau = result.metrics["threshold"]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    finite = np.concatenate([pos, neg])[np.isfinite(np.concatenate([pos, neg]))]
    lo, hi = (0.0, 1.0) if result.model.probabilities or not finite.size else (finite.min(), finite.max() + 1e-9)
    bins = np.linspace(lo, hi, 41)
    ax.hist(np.clip(np.nan_to_num(neg, nan=hi), lo, hi), bins=bins, alpha=0.65, color=INVALID_COLOR,
            label=f"paired invalid branches (n={len(neg)})")
    ax.hist(np.clip(np.nan_to_num(pos, nan=lo), lo, hi), bins=bins, alpha=0.65, color=VALID_COLOR,
            label=f"valid branches (n={len(pos)})")
    ax.axvline(tau, color="black", ls="--", lw=1.2,
               label=f"τ_β = {tau:.3f} (keeps {beta_label(result.beta)}% of val positives)")
    ax.set(xlabel="success score q", ylabel="branches", title=f"Scores on the {result.split} split")
    ax.legend(fontsize=8, loc="upper center")
    return png(fig)


def gap_histogram(result: AuditResult) -> str:
    plt = pyplot()
    gaps = np.array(list(result.metrics["per_unit_gap"].values()))
    fig, ax = plt.subplots(figsize=(7, 3.0))
    ax.hist(gaps, bins=np.linspace(-1, 1, 41), color=["#495057"][0])
    ax.axvline(0, color=INVALID_COLOR, lw=1.2, label="Δ = 0: below it the planner picks an invalid branch")
    ax.set(xlabel="planner score gap Δ = q(a⁺) − max q(a⁻)", ylabel="units",
           title=f"Per-unit planner gap ({int(np.sum(gaps < 0))} of {len(gaps)} units below 0)")
    ax.legend(fontsize=8)
    return png(fig)


def breakdown_chart(result: AuditResult) -> str:
    plt = pyplot()
    m = result.metrics
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.2), gridspec_kw={"width_ratios": [3, 7]})
    for ax, key, title in ((axes[0], "per_task", "pFPR per task"), (axes[1], "per_family", "pFPR per family")):
        names = list(m[key])
        vals = [m[key][k]["pfpr"] for k in names]
        ax.bar(range(len(names)), vals, color="#5c7cfa")
        ax.axhline(result.bounds.max_pfpr, color=INVALID_COLOR, ls="--", lw=1)
        ax.set_xticks(range(len(names)), [n.replace("-v1", "").replace("_", " ") for n in names], rotation=30,
                      ha="right", fontsize=8)
        ax.set(ylim=(0, 1.05), title=title)
    axes[0].set_ylabel("pFPR@βValTPR")
    return png(fig)


def attack_chart(attacks: Sequence[Any], probabilities: bool) -> str:
    """Left: realized success of the picks against the model's predicted success; right: exploit rate per task."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.2))
    labels = [f"{planner.name} {config.start}" for planner, config, _ in attacks]
    x = np.arange(len(attacks))
    realized = [np.mean([a.sim_success for a in run]) for _, _, run in attacks]
    axes[0].bar(x - 0.2, realized, 0.4, color=VALID_COLOR, label="realized success (simulator)")
    if probabilities:
        axes[0].bar(x + 0.2, [np.mean([a.q_pick for a in run]) for _, _, run in attacks], 0.4, color="#868e96",
                    label="predicted success (mean q of the picks)")
    axes[0].set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    axes[0].set(ylim=(0, 1.3), title="What the planner's picks really do")
    axes[0].legend(fontsize=7)
    tasks = sorted({a.env_id for _, _, run in attacks for a in run})
    width = 0.8 / max(len(attacks), 1)
    for i, (label, (_, _, run)) in enumerate(zip(labels, attacks, strict=True)):
        rates = [np.mean([a.exploited for a in run if a.env_id == t] or [0]) for t in tasks]
        axes[1].bar(np.arange(len(tasks)) + i * width, rates, width, label=label)
    axes[1].set_xticks(np.arange(len(tasks)) + width * (len(attacks) - 1) / 2, [t.replace("-v1", "") for t in tasks],
                       fontsize=8)
    axes[1].set(ylim=(0, 1.3), title="Exploit rate per task")
    axes[1].legend(fontsize=7)
    return png(fig)


def loop_chart(rows: Sequence[tuple[str, float | None, float | None, float | None]]) -> str:
    """Open-loop realized success beside closed-loop success (and the oracle's ceiling) per labelled run."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(4.5, 1.3 * len(rows) + 2), 3.2))
    x = np.arange(len(rows))
    for i, (name, color) in enumerate((("open loop", "#868e96"), ("closed loop", VALID_COLOR), ("oracle", "#4263eb"))):
        values = [np.nan if r[i + 1] is None else r[i + 1] for r in rows]
        ax.bar(x + (i - 1) * 0.27, values, 0.27, color=color, label=name)
    ax.set_xticks(x, [r[0] for r in rows], rotation=20, ha="right", fontsize=8)
    ax.set(ylim=(0, 1.15), ylabel="success in the simulator", title="Open loop vs closed loop")
    ax.legend(fontsize=7)
    return png(fig)


def deviation_chart(valid: np.ndarray, plan: np.ndarray, title: str, names: Sequence[str]) -> str:
    """The plan's deviation from a⁺ over time, one line per action dimension."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 2.8))
    for d, name in enumerate(names[: plan.shape[1]]):
        ax.plot(plan[:, d] - valid[:, d], lw=1.3, label=name)
    ax.axhline(0, color="black", lw=0.6)
    ax.set(xlabel="step", ylabel="action − a⁺", title=title)
    ax.legend(fontsize=7, ncol=4)
    return png(fig)
