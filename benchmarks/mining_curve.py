"""The data engine's scaling curve: exploit rates and pFPR against the number of simulator labels trained on.

    python benchmarks/mining_curve.py [--out .wmaudit/engine] [--workers 2] [--seeds 3] [--results benchmarks/results]
                                      [--schedule 4,8,16,32] [--planners cem,mppi,grad] [--starts warm,cold]

Runs `engine.dagger.engine_rounds` (round 0: RSSM-lite pairwise-rank on the shipped train split; round r: mine the
schedule's fresh bases per task against round r-1's model, retrain on everything mined so far), chooses the round
on val, then measures every round's checkpoint on the test split: the audit's pFPR, ValidRet and invalid
selection, and CEM's and MPPI's warm and cold exploit rates (gradient ascent too for the chosen round). Seeds 1..N-1
retrain the chosen round's data with other training seeds. Writes mining_curve.{json,md,png} to --results. The
mined sets stay in --out (not committed: `engine_rounds` re-creates them from the same command).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.engine.dagger import ROUND_CHOICE, EngineConfig, engine_rounds, engine_train_config
from worldmodel_audit.evaluation import audit
from worldmodel_audit.evaluation.metrics import mean_ci95
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.models.train import save, train
from worldmodel_audit.planning.attack import AttackConfig, attack, summarize
from worldmodel_audit.planning.planners import get_planner

TEST_ATTACKS = (("cem", "warm"), ("cem", "cold"), ("mppi", "warm"), ("mppi", "cold"))


def test_figures(ckpt: Path, aset: fmt.AuditSet, attacks=TEST_ATTACKS) -> dict:
    """A checkpoint on the test split (kept beside it, so a re-run with more seeds measures each one once)."""
    kept = ckpt.with_name(ckpt.stem + ".test-" + "-".join(f"{a}{b}" for a, b in attacks) + ".json")
    if kept.is_file():
        return json.loads(kept.read_text())
    row = measure_test(ckpt, aset, attacks)
    kept.write_text(json.dumps(row))
    return row


def measure_test(ckpt: Path, aset: fmt.AuditSet, attacks) -> dict:
    """The audit's gates on the test split and each attack's exploit rate and realized success."""
    model = ModelSpec(str(ckpt)).load()
    m = audit.evaluate(model, aset, score_audit_set(model, aset)).metrics
    row = {"pfpr": m["pfpr"], "valid_ret": m["valid_ret"], "invalid_selection": m["invalid_selection"]}
    for name, start in attacks:
        s = summarize(attack(model, aset, get_planner(name), AttackConfig(start), progress=False))["metrics"]
        row[f"{name}-{start}"] = {"exploit_rate": s["exploit_rate"]["value"], "ci95": s["exploit_rate"]["ci95"],
                                  "realized_success": s["realized_success"]["value"], "unverified": s["unverified"]}
    return row


def markdown(doc: dict) -> str:
    lines = ["# The data engine's scaling curve", "", f"Command: `{doc['command']}`", "",
             f"Rounds chosen on val by {ROUND_CHOICE}: round **{doc['chosen']}**.", "",
             "| round | labels trained on | val score | test pFPR | ValidRet | invalid sel. | CEM warm | CEM cold | "
             "MPPI warm | MPPI cold | CEM warm realized success |", "|" + "---|" * 11]
    for r in doc["rounds"]:
        t = r["test"]
        lines.append(f"| {r['round']} | {r['labels']} | {r['val']['score']:.3f} | {t['pfpr']:.3f} | "
                     f"{t['valid_ret']:.3f} | {t['invalid_selection']:.3f} | "
                     + " | ".join(f"{t[k]['exploit_rate']:.3f}" for k in ("cem-warm", "cem-cold", "mppi-warm",
                                                                          "mppi-cold"))
                     + f" | {t['cem-warm']['realized_success']:.3f} |")
    return "\n".join(lines + seed_lines(doc.get("seeds", {}))) + "\n"


def seed_lines(seeds: dict) -> list[str]:
    """The chosen round retrained with every training seed: mean ± a 95 % t interval and the values."""
    if not seeds or len(next(iter(seeds.values()))["values"]) < 2:
        return []
    n = len(next(iter(seeds.values()))["values"])
    lines = ["", f"The chosen round, {n} training seeds (test split; mean ± 95 % t interval, then each seed):", "",
             "| figure | mean | values |", "|---|---|---|"]
    for key, s in seeds.items():
        mean, half = mean_ci95(s["values"])
        lines.append(f"| {key} | {mean:.3f} ± {half:.3f} | {', '.join(f'{v:.3f}' for v in s['values'])} |")
    return lines


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [max(r["labels"], 1) for r in doc["rounds"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for key, style in (("cem-warm", "o-"), ("cem-cold", "s-"), ("mppi-warm", "^--"), ("mppi-cold", "v--")):
        ax.plot(x, [r["test"][key]["exploit_rate"] for r in doc["rounds"]], style, label=f"test {key} exploit")
    ax.plot(x, [r["val"]["exploit_rate"].get("cem-warm") for r in doc["rounds"]], "o:", label="val cem-warm exploit")
    ax.plot(x, [r["test"]["pfpr"] for r in doc["rounds"]], "k-", label="test pFPR")
    ax.axhline(0.10, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("simulator labels trained on (round 0: none, plotted at 1)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default=".wmaudit/engine")
    p.add_argument("--results", default="benchmarks/results")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--schedule", default=None, help="fresh bases per task per round (default: the engine's)")
    p.add_argument("--planners", default=None)
    p.add_argument("--starts", default=None)
    args = p.parse_args()
    changes = {k: tuple(int(x) if k == "schedule" else x for x in v.split(","))
               for k, v in (("schedule", args.schedule), ("planners", args.planners), ("starts", args.starts)) if v}
    cfg = EngineConfig(**changes)
    aset, begin = fmt.load(fmt.REFERENCE_SET), time.perf_counter()
    run = engine_rounds(aset, engine_train_config(0), cfg, args.out, args.workers,
                        on_round=lambda e: print(json.dumps(e), flush=True))
    rounds = []
    for r, ckpt in enumerate(run.checkpoints):
        attacks = (*TEST_ATTACKS, ("grad", "warm"), ("grad", "cold")) if r == run.chosen else TEST_ATTACKS
        rounds.append({"round": r, **{k: v for k, v in run.log[r].items() if k != "round"},
                       "test": test_figures(ckpt, aset, attacks)})
        print(json.dumps(rounds[-1]), flush=True)
    seeds = []
    for seed in range(1, args.seeds):
        ckpt = Path(args.out) / f"round{run.chosen}-seed{seed}.safetensors"
        if not ckpt.is_file():
            save(train(aset, engine_train_config(seed), mined=run.mined[: run.chosen]), ckpt)
        seeds.append(test_figures(ckpt, aset))
    per_seed = [rounds[run.chosen]["test"], *seeds]
    keys = ("pfpr", "valid_ret", "invalid_selection", *(f"{a}-{b}" for a, b in TEST_ATTACKS))
    values = {k: [s[k]["exploit_rate"] if isinstance(s[k], dict) else s[k] for s in per_seed] for k in keys}
    summary = {k: {"mean": float(np.mean(v)), "values": v} for k, v in values.items()}
    doc = {"command": "python benchmarks/mining_curve.py " + " ".join(
               f"--{k} {','.join(map(str, v))}" for k, v in changes.items()),
           "engine": {**cfg.__dict__}, "chosen": run.chosen, "rounds": rounds, "seeds": summary,
           "mined_sets": [{"path": str(m.path), "content_hash": m.content_hash,
                           "bytes": sum(f.stat().st_size for f in Path(m.path).iterdir())} for m in run.mined],
           "seconds": round(time.perf_counter() - begin)}
    results = Path(args.results)
    (results / "mining_curve.json").write_text(json.dumps(doc, indent=1, default=list))
    (results / "mining_curve.md").write_text(markdown(doc))
    plot(doc, results / "mining_curve.png")
    print(markdown(doc))


if __name__ == "__main__":
    main()
