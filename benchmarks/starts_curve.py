"""The starts-scaling curve of the planner-conservative regime (issue 33, item 3).

Each point trains on the shipped set's train split plus the first N − 35 fresh starts per task of the `--starts`
sets (`wmaudit starts`, seeds never of a val/test unit), one model per training seed, then runs the attack's
planners (batched, as the regime's checks do) from every train, val and test start, replaying each pick that beats
a⁺. Warm realized success is 1 − the warm exploit rate (a pick that does not beat a⁺ leaves a⁺ executed). Every
(N, seed) run is saved under `--work` as it finishes, so a stopped curve resumes; the table pools the seeds' starts
(Wilson 95 % intervals) and gives the spread of the seeds' rates.

    .venv/bin/python benchmarks/starts_curve.py --starts DIR [--starts DIR] --counts 35,100,300 --seeds 0,1,2 \
        --work /tmp/curve [--max-steps 600] [--jobs 2] [--out benchmarks/results/starts_curve.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worldmodel_audit.core.defaults import CONSERVATIVE_REGIME
from worldmodel_audit.core.fileio import write_text
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation.metrics import wilson
from worldmodel_audit.models import checkpoint
from worldmodel_audit.models import train as tr

SPLITS = ("train", "val", "test")


def starts_view(paths: list[str], per_task: int) -> fmt.AuditSet | None:
    """The first `per_task` starts of each task across the sets (by seed), as one set view (None: no starts)."""
    if per_task <= 0:
        return None
    sets = [fmt.load(p) for p in paths]
    chosen = []
    for task in sets[0].env_ids:
        mine = sorted((b for s in sets for b in s.branches if b.env_id == task and b.role == "positive"),
                      key=lambda b: b.seed)
        if len(mine) < per_task:
            raise SystemExit(f"the --starts sets hold {len(mine)} starts of {task}, the curve needs {per_task}")
        chosen += mine[:per_task]
    return fmt.AuditSet(sets[0].path, sets[0].manifest, chosen, verified=True)


def run_point(args: tuple[list[str], int, int, str, int, bool]) -> dict[str, Any]:
    """Train (or reload, and with `refit` fit its plan prior afresh) one (N, seed) model and check it on every
    split; saved as JSON under `work`."""
    paths, count, seed, work, max_steps, refit = args
    out = Path(work) / f"n{count}-s{seed}.json"
    if out.exists():
        return json.loads(out.read_text())
    ref = fmt.load(fmt.REFERENCE_SET, verify=False)
    own = min(sum(b.split == "train" and b.role == "positive" and b.env_id == t for b in ref.branches)
              for t in ref.env_ids)
    extra = starts_view(paths, count - own)
    ckpt = Path(work) / f"n{count}-s{seed}.safetensors"
    begin = time.perf_counter()
    if ckpt.exists():
        model, trained = checkpoint.load(ckpt), None
        if refit:
            branches = tr.regime_branches(ref, CONSERVATIVE_REGIME, (), [extra] if extra else ())
            starts = tr.tensors([b for b in branches if b.role == "positive"], model.adapter.layout)
            model.attach_plan_prior(tr.fit_plan_prior(starts, model.adapter.layout))
    else:
        cfg = dataclasses.replace(tr.default_config("rssm-lite", CONSERVATIVE_REGIME), seed=seed, max_steps=max_steps)
        result = tr.train(ref, cfg, progress=False, mined=[extra] if extra else ())
        tr.save(result, ckpt)
        model, trained = result.model, result.stopping
    train_s = time.perf_counter() - begin
    record: dict[str, Any] = {"count": count, "seed": seed, "max_steps": max_steps, "train_seconds": train_s,
                              "stopping": trained, "prior_refitted": refit and trained is None}
    for split in SPLITS:
        branches = [b for b in ref.branches if b.split == split and b.role == "positive"]
        begin = time.perf_counter()
        check = tr.planner_check(model, ref, branches)
        record[split] = {"starts": check["starts"], "exploit": check["exploit"], "proxy": check["proxy"],
                         "seconds": time.perf_counter() - begin}
    write_text(out, json.dumps(record, indent=1))
    return record


def prior_table(paths: list[str], counts: list[int]) -> str:
    """Per N and task: the plan prior's RMSE on the val a⁺, its median ball width (per plan entry) and the share of
    val a⁺ inside their balls (what the audit's val threshold needs)."""
    ref = fmt.load(fmt.REFERENCE_SET, verify=False)
    layout = checkpoint.load(checkpoint.reference_checkpoint("rssm-lite-pairwise-rank")).adapter.layout
    val = tr.tensors([b for b in ref.branches if b.split == "val" and b.role == "positive"], layout)
    features = torch.cat([val.obs[:, 0], val.goal], -1).double()
    own = min(sum(b.split == "train" and b.role == "positive" and b.env_id == t for b in ref.branches)
              for t in ref.env_ids)
    lines = ["| starts/task | " + " | ".join(f"{t}: val RMSE, ball sd, val a⁺ inside" for t in layout.tasks) + " |",
             "|---|" + "---|" * len(layout.tasks)]
    for count in counts:
        extra = starts_view(paths, count - own)
        branches = tr.regime_branches(ref, CONSERVATIVE_REGIME, (), [extra] if extra else ())
        prior = tr.fit_plan_prior(tr.tensors([b for b in branches if b.role == "positive"], layout), layout)
        cells = []
        for i, part in enumerate(prior.tasks):
            mine = val.task == i
            mean, variance = part(features[mine])
            inside = prior.penalty_within(mean, variance, val.actions[mine]) == 0
            rmse = (mean - val.actions[mine].flatten(1).double()).square().mean().sqrt()
            width, share = float(variance.sqrt().median()), float(inside.double().mean())
            cells.append(f"{float(rmse):.3f}, {width:.3f}, {share:.2f}")
        lines.append(f"| {count} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table(records: list[dict[str, Any]]) -> str:
    """One row per (N, split): per planner-start the pooled exploit rate, its interval and the seeds' range."""
    runs = list(records[0]["test"]["exploit"])
    lines = ["| starts/task | split | seeds | " + " | ".join(runs) + " |", "|---|---|---|" + "---|" * len(runs)]
    for count in sorted({r["count"] for r in records}):
        for split in SPLITS:
            rows = [r for r in records if r["count"] == count]
            cells = []
            for run in runs:
                rates = [r[split]["exploit"][run] for r in rows]
                n = sum(r[split]["starts"] for r in rows)
                k = round(sum(rate * r[split]["starts"] for rate, r in zip(rates, rows, strict=True)))
                lo, hi = wilson(k, n)
                cells.append(f"{k / n:.3f} ({lo:.2f}–{hi:.2f}; seeds {min(rates):.2f}–{max(rates):.2f})")
            lines.append(f"| {count} | {split} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def trend(records: list[dict[str, Any]], split: str = "test", target: float = 0.10) -> str:
    """Per planner-start: the least-squares slope of the seeds' exploit rates against log10 N and, where it falls by
    more than twice its standard error, the N at which the line reaches `target`."""
    counts = np.log10([r["count"] for r in records])
    if len(set(counts)) < 2 or len(records) < 4:
        return f"{split} trend: needs at least two starts counts and four runs"
    lines = [f"{split} trend (exploit rate against log10 starts/task, least squares over the seeds' runs):"]
    for run in records[0][split]["exploit"]:
        rates = np.array([r[split]["exploit"][run] for r in records])
        if rates.max() <= target:
            lines.append(f"- {run}: at most {target:.2f} at every point")
            continue
        (slope, intercept), cov = np.polyfit(counts, rates, 1, cov=True)
        se = float(np.sqrt(cov[0, 0]))
        text = f"- {run}: {slope:+.3f} per decade (se {se:.3f})"
        if slope + 2 * se < 0:
            text += f"; the line reaches {target:.2f} at about {10 ** ((target - intercept) / slope):,.0f} starts/task"
        else:
            text += "; no fall beyond twice its standard error, so no number of starts follows from it"
        lines.append(text)
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", action="append", default=[], help="a `wmaudit starts` set (repeatable)")
    p.add_argument("--counts", default="35,100,300", help="training starts per task, the shipped 35 included")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--work", required=True, help="where each run's checkpoint and figures are kept (resumable)")
    p.add_argument("--max-steps", type=int, default=600,
                   help="the regime's step cap; 600, its paired steps: the plan prior alone, no conservative steps")
    p.add_argument("--refit-prior", action="store_true",
                   help="fit the plan prior of a model already in --work afresh (this tree's fit) before checking")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", help="also write the table here (markdown)")
    args = p.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    points = [(args.starts, int(c), int(s), args.work, args.max_steps, args.refit_prior)
              for c in args.counts.split(",") for s in args.seeds.split(",")]
    begin = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        records = list(pool.map(run_point, points))
    counts = sorted({r["count"] for r in records})
    text = "\n\n".join((table(records), trend(records), prior_table(args.starts, counts)))
    walls = {r["count"]: [] for r in records}
    for r in records:
        walls[r["count"]].append(r["train_seconds"] + sum(r[s]["seconds"] for s in SPLITS))
    text += "\n\nper run (train + checks), seconds: " + ", ".join(
        f"N={c}: {np.mean(w):.0f}" for c, w in walls.items()) + f"; curve wall {time.perf_counter() - begin:.0f} s"
    print(text)
    if args.out:
        write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
