"""One RSSM-lite training run's cost, measured side by side in one process (the target is ≤ 60 s a run).

    python benchmarks/bench_train.py [--steps 30] [--json PATH]

Each variant trains the shipped set's pairwise-rank recipe for `--steps` optimiser steps (after 3 warm-up steps)
and reports seconds per step and the projected full run: the shipped recipe (batch 64, 600 steps, one torch
thread, as `wmaudit reproduce` runs it), the same loop indexing each step out of the sequences (`[:, t]`, how the
loop took its steps before unbind; the same numbers bit for bit), the recipe on two threads (what a lone
`wmaudit train` could use), batch 128 (cost per sample seen), and the planner-robust model's selected settings.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import torch

from worldmodel_audit.core.defaults import ADVERSARIAL_REGIME
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models import rssm
from worldmodel_audit.models import train as tr


def indexed_steps(sequence: torch.Tensor) -> list[torch.Tensor]:
    """Each step as `sequence[:, t]`: what the RSSM-lite loop did before it took its steps with unbind."""
    return [sequence[:, t] for t in range(sequence.shape[1])]


def seconds_per_step(aset: fmt.AuditSet, cfg: tr.TrainConfig, steps: int, threads: int, indexed: bool = False
                     ) -> float:
    torch.set_num_threads(threads)
    unbound, rssm._steps = rssm._steps, indexed_steps if indexed else rssm._steps
    try:
        tr._train(aset, replace(cfg, steps=3), progress=False)  # warm-up
        return tr._train(aset, replace(cfg, steps=steps), progress=False).seconds / steps
    finally:
        rssm._steps = unbound


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    aset = fmt.load(fmt.REFERENCE_SET)
    shipped = tr.default_config("rssm-lite", "pairwise-rank")
    selected = tr.default_config("rssm-lite", ADVERSARIAL_REGIME)
    variants = {"shipped recipe, 1 thread": (shipped, 1, False), "steps indexed [:, t]": (shipped, 1, True),
                "shipped recipe, 2 threads": (shipped, 2, False),
                "batch 128, 1 thread": (replace(shipped, batch_size=128), 1, False),
                "selected settings, 1 thread": (replace(selected, regime="pairwise-rank"), 1, False)}
    rows = {}
    for name, (cfg, threads, indexed) in variants.items():
        per_step = seconds_per_step(aset, cfg, args.steps, threads, indexed)
        rows[name] = {"seconds_per_step": per_step, "steps": cfg.steps, "batch_size": cfg.batch_size,
                      "hidden": cfg.hidden, "projected_run_seconds": per_step * cfg.steps,
                      "per_sample_vs_shipped": None}
    base = rows["shipped recipe, 1 thread"]
    for name, row in rows.items():
        row["per_sample_vs_shipped"] = (row["seconds_per_step"] / row["batch_size"]) / (
            base["seconds_per_step"] / base["batch_size"])
        print(f"{name:28s} {row['steps']:4d} steps x batch {row['batch_size']:3d}, hidden {row['hidden']:3d}: "
              f"{row['seconds_per_step'] * 1000:6.1f} ms/step -> {row['projected_run_seconds']:5.1f} s a run; "
              f"per sample {row['per_sample_vs_shipped']:.2f}x shipped")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
