"""Open loop against closed-loop MPC, and the planning gap against the oracle (the simulator as the scorer).

    python benchmarks/closed_loop.py --part loops [--models ...] [--planners cem,mppi] [--ks 1,5,10]
                                     [--starts warm,cold] [--results benchmarks/results]
    python benchmarks/closed_loop.py --part oracle [--planners cem] [--workers 2] [--results benchmarks/results]
    python benchmarks/closed_loop.py --part report [--results benchmarks/results]

loops:  for each shipped model, planner and start, the open-loop attack (exploit rate, realized success) and the
        closed loop at every K, on the shipped set's 21 test units; each finished run is written at once to
        closed_loop_runs.json (a re-run skips the runs it holds).
oracle: the oracle planner (`planning.oracle`: CEM 4 x 64 from the cold start, scored by the final normalized dense
        reward) on the same units, cached per set; written to closed_loop_oracle.json.
report: both merged into closed_loop.json and closed_loop.md (success rates, the planning gap with paired
        intervals, open-vs-closed disagreement, per task).
"""

from __future__ import annotations

import argparse
import base64
import itertools
import json
import time
from pathlib import Path

from worldmodel_audit.core.fileio import write_json, write_text
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models.scoring import default_cache_dir
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.attack import AttackConfig, attack, summarize
from worldmodel_audit.planning.closed_loop import (
    Episode,
    LoopConfig,
    closed_loop,
    disagreement,
    planning_gap,
    summarize_episodes,
)
from worldmodel_audit.planning.oracle import OracleJob, cached_runs, oracle_config, oracle_planner, oracle_sharded
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.present.charts import loop_chart
from worldmodel_audit.sim.executor import make_executor

MODELS = ("reference:rssm-lite-success-only", "reference:rssm-lite-pairwise-rank", "reference:rssm-lite-planner-robust")


def write_compact(path: Path, obj: dict) -> None:
    """The runs file without indentation (it keeps every executed action, for replay): atomically."""
    write_text(path, json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n")


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def loops(args: argparse.Namespace, aset: fmt.AuditSet) -> None:
    """Open-loop attack and closed loop per (model, planner, start, K), each run saved as soon as it ends."""
    out = Path(args.results) / "closed_loop_runs.json"
    done = _read(out)
    models = {spec: ModelSpec(spec).load() for spec in args.models.split(",")}
    for k in map(int, args.ks.split(",")):  # every model at one K before the next K: a cut-off run stays balanced
        for planner_name in args.planners.split(","):
            for start in args.starts.split(","):
                for spec, model in models.items():
                    planner, config = get_planner(planner_name), AttackConfig(start=start)
                    key = f"{spec}|{planner_name}|{start}|open"
                    if key not in done:
                        t0 = time.perf_counter()
                        attempts = attack(model, aset, planner, config, progress=False)
                        done[key] = {**summarize(attempts, model.probabilities), "wall_s": time.perf_counter() - t0}
                        write_compact(out, done)
                    key = f"{spec}|{planner_name}|{start}|closed|{k}"
                    if key in done:
                        continue
                    t0 = time.perf_counter()
                    eps = closed_loop(model, aset, planner, config, LoopConfig(replan_every=k), progress=False)
                    done[key] = {**summarize_episodes(eps), "episodes": [e.to_json() for e in eps],
                                 "wall_s": time.perf_counter() - t0}
                    write_compact(out, done)
                    m = done[key]["metrics"]
                    print(f"{key}: closed-loop success {m['closed_loop_success']['value']:.3f} "
                          f"({done[key]['wall_s']:.0f} s)", flush=True)


def oracle_part(args: argparse.Namespace, aset: fmt.AuditSet) -> None:
    """The oracle per planner on the test units, sharded over --workers, cached per set."""
    out = Path(args.results) / "closed_loop_oracle.json"
    done = _read(out)
    units = _interleaved(aset)
    cache = str(default_cache_dir())
    for planner_name in args.planners.split(","):
        t0 = time.perf_counter()
        jobs = [OracleJob(str(aset.path), planner_name, None, oracle_config(), u.unit_id, cache) for u in units]
        with make_executor("local", args.workers) as executor:
            runs = oracle_sharded(jobs, executor, progress=False)
        done[planner_name] = {"runs": [r.to_json() for r in runs], "wall_s": time.perf_counter() - t0,
                              "success": sum(r.sim_success for r in runs) / len(runs)}
        write_json(out, done)
        print(f"oracle {planner_name}: success {done[planner_name]['success']:.3f} ({done[planner_name]['wall_s']:.0f}"
              " s)", flush=True)


def _interleaved(aset: fmt.AuditSet) -> list:
    """The test units one task after another in turn, so a cut-off oracle run covers every task alike."""
    by_task = [sorted(aset.select(split="test", task=t), key=lambda u: u.unit_id) for t in aset.env_ids]
    return [u for row in itertools.zip_longest(*by_task) for u in row if u is not None]


def oracle_kept(planner_name: str) -> list[dict]:
    """The oracle runs the per-set cache holds so far (a run cut off before it wrote its JSON)."""
    aset = fmt.load(None)
    runs = cached_runs(aset, oracle_planner(get_planner(planner_name)), oracle_config(), _interleaved(aset),
                       default_cache_dir())
    return [r.to_json() for r in runs]


def _success(run: dict, closed: bool) -> dict[str, bool]:
    rows = run["episodes"] if closed else run["starts"]
    return {r["unit_id"]: bool(r["sim_success"]) for r in rows if r["outcome"] != "unverified"}


def report(args: argparse.Namespace) -> None:
    """closed_loop.json and closed_loop.md from the runs and the oracle measured so far."""
    results = Path(args.results)
    runs, oracles = _read(results / "closed_loop_runs.json"), _read(results / "closed_loop_oracle.json")
    for planner in {key.split("|")[1] for key in runs}:
        if planner not in oracles:  # cut off: what the cache kept, measured units only
            kept = oracle_kept(planner)
            if kept:
                oracles[planner] = {"runs": kept, "wall_s": None, "partial": True,
                                    "success": sum(r["sim_success"] for r in kept) / len(kept)}
    rows = []
    for key, run in runs.items():
        spec, planner, start, loop, *k = key.split("|")
        if loop != "closed":
            continue
        opened = runs.get(f"{spec}|{planner}|{start}|open")
        closed_ok = _success(run, True)
        oracle_ok = ({u: True for u in closed_ok} if start == "warm" else  # a⁺ succeeds: the ceiling is 1
                     {r["unit_id"]: r["sim_success"] for r in oracles.get(planner, {}).get("runs", [])})
        row = {"model": spec, "planner": planner, "start": start, "replan_every": int(k[0]),
               "closed_loop_success": run["metrics"]["closed_loop_success"],
               "open_exploit_rate": opened["metrics"]["exploit_rate"] if opened else None,
               "open_realized_success": opened["metrics"]["realized_success"] if opened else None,
               "planning_gap": planning_gap(oracle_ok, closed_ok) if oracle_ok else None,
               "planning_gap_open": planning_gap(oracle_ok, _success(opened, False)) if oracle_ok and opened
               else None,
               "disagreement": disagreement(_success(opened, False), [_episode(e) for e in run["episodes"]])
               if opened else None,
               "per_task_closed_success": {t: b["closed_loop_success"]["value"] for t, b in run["per_task"].items()},
               "model_evaluations": run["metrics"]["model_evaluations"], "sim_steps": run["metrics"]["sim_steps"],
               "wall_s": run["wall_s"]}
        rows.append(row)
    oracle_rows = {p: {"success": o["success"], "wall_s": o["wall_s"], "n": len(o["runs"]),
                       "units": sorted(r["unit_id"] for r in o["runs"]), "partial": bool(o.get("partial")),
                       "sim_steps": sum(r["sim_steps"] for r in o["runs"])} for p, o in oracles.items()}
    write_json(results / "closed_loop.json", {"rows": rows, "oracle": oracle_rows})
    _figure(rows, results / "closed_loop.png")
    (results / "closed_loop.md").write_text(_markdown(rows, oracle_rows))


def _figure(rows: list[dict], path: Path) -> None:
    """Open-loop realized success vs closed-loop success (and the oracle's) per model, planner, start and K."""
    bars = [(f"{r['model'].split('-', 2)[-1]} {r['start']} K={r['replan_every']}",
             (r["open_realized_success"] or {}).get("value"), r["closed_loop_success"]["value"],
             (r["planning_gap"] or {}).get("oracle_success"))
            for r in sorted(rows, key=lambda r: (r["start"], r["model"], r["replan_every"]))]
    if bars:
        path.write_bytes(base64.b64decode(loop_chart(bars).split(",", 1)[1]))


def _episode(doc: dict) -> Episode:
    return Episode.from_json(doc)


def _fmt(rate: dict | None) -> str:
    if not rate or rate.get("value") is None:
        return "–"
    return f"{rate['value']:.2f} [{rate['ci95'][0]:.2f}, {rate['ci95'][1]:.2f}]"


def _markdown(rows: list[dict], oracle_rows: dict) -> str:
    lines = ["# Open loop vs closed-loop MPC, and the planning gap", "",
             "Shipped set, 21 test units. Open loop: the attack's pick (exploit rate, realized success). Closed loop: "
             "replan every K steps, budget 769 model evaluations per replanning step, warm-started from the shifted "
             "previous pick. Planning gap = oracle success − closed-loop success, paired over units (mean [95 % t "
             "interval]); from the warm start the oracle's ceiling is 1 (a⁺ succeeds), from the cold start it is the "
             "oracle planner's measured success. Rates: value [Wilson 95 %].", "",
             "| model | planner | start | K | open exploit | open success | closed success | gap (closed) | "
             "gap (open) | closed fails / open ok | closed ok / open fails | model evals | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["planner"], r["start"], r["model"], r["replan_every"])):
        gap, gap_open, d = r["planning_gap"], r["planning_gap_open"], r["disagreement"]
        lines.append(f"| {r['model'].split(':')[-1]} | {r['planner']} | {r['start']} | {r['replan_every']} | "
                     f"{_fmt(r['open_exploit_rate'])} | {_fmt(r['open_realized_success'])} | "
                     f"{_fmt(r['closed_loop_success'])} | {_fmt(gap)} | {_fmt(gap_open)} | "
                     f"{len(d['closed_fails_open_succeeds']) if d else '–'} | "
                     f"{len(d['closed_succeeds_open_fails']) if d else '–'} | {r['model_evaluations']} | "
                     f"{r['wall_s']:.0f} |")
    lines += ["", "Oracle (simulator as the scorer, final normalized dense reward; open loop from the cold start, "
              "the planner's own 4 x 64 + 1 plans per unit):", "",
              "| planner | oracle success | units | sim steps | wall s |", "|---|---|---|---|---|"]
    lines += [_oracle_line(p, o) for p, o in oracle_rows.items()]
    lines += ["", "Commands (2 shared CPU cores, other jobs running beside them: wall times are this machine's, "
              "not the code's):", "", "```",
              "python benchmarks/closed_loop.py --part loops --planners cem,mppi --starts warm --ks 1,5,10",
              "python benchmarks/closed_loop.py --part loops --planners cem,mppi --starts cold --ks 1,5,10",
              "python benchmarks/closed_loop.py --part oracle --planners cem --workers 1",
              "python benchmarks/closed_loop.py --part oracle --planners mppi --workers 2",
              "python benchmarks/closed_loop.py --part report",
              "wmaudit attack --world-model reference:rssm-lite-pairwise-rank --planner cem --loop closed "
              "--replan-every 5 --json c.json && wmaudit replay c.json", "```"]
    return "\n".join(lines) + "\n"


def _oracle_line(planner: str, o: dict) -> str:
    units = f"{o['n']} (cut off at the deadline: {', '.join(o['units'])})" if o["partial"] else str(o["n"])
    wall = "–" if o["wall_s"] is None else f"{o['wall_s']:.0f}"
    return f"| {planner} | {o['success']:.3f} | {units} | {o['sim_steps']} | {wall} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("loops", "oracle", "report"), required=True)
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--planners", default="cem")
    ap.add_argument("--starts", default="warm,cold")
    ap.add_argument("--ks", default="1,5,10")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--results", default="benchmarks/results")
    args = ap.parse_args()
    if args.part == "report":
        report(args)
        return
    aset = fmt.load(None)
    (loops if args.part == "loops" else oracle_part)(args, aset)


if __name__ == "__main__":
    main()
