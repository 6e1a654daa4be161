"""Hypothesis search (with `target`) vs uniform random λ at an equal simulator-call budget, and how far the
shrunk λ lies from the simulator's bisected success/failure boundary.

    python benchmarks/bench_search.py [--budget 30] [--models reference:rssm-lite-success-only,...]

Counts are distinct verified false successes (planner mode, test-split bases). Both strategies run in this one
process on the same simulator env, case after case, so their figures are measured side by side.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from worldmodel_audit import search
from worldmodel_audit.dataset import format as audit_set
from worldmodel_audit.models.spec import load_model

CASES = (("PickCube-v1", "open-lift"), ("PickCube-v1", "grasp-offset"), ("PickCube-v1", "goal-shift"),
         ("StackCube-v1", "no-release-stack"), ("StackCube-v1", "place-offset"),
         ("PushCube-v1", "wrong-direction-push"), ("PushCube-v1", "push-short"))
MODELS = ("reference:rssm-lite-success-only", "reference:rssm-lite-pairwise-rank")


def grid_steps(params: dict[str, int]) -> int:
    return max(abs(v) for v in params.values())


def run_case(model, aset, env_id: str, op: str, budget: int, seed: int) -> dict:
    t0 = time.perf_counter()
    hyp = search.search(model, aset, search.SearchConfig(op, task=env_id, budget=budget, fail_fast=False, seed=seed))
    t1 = time.perf_counter()
    rnd = search.random_search(model, aset, search.SearchConfig(op, task=env_id, budget=budget, seed=seed))
    t2 = time.perf_counter()
    row = {"task": env_id, "operator": op, "budget": budget, "hypothesis_found": len(hyp.found),
           "random_found": len(rnd.found), "hypothesis_calls": hyp.sim_calls, "random_calls": rnd.sim_calls,
           "hypothesis_vacuous": hyp.vacuous, "random_vacuous": rnd.vacuous,
           "hypothesis_s": round(t1 - t0, 1), "random_s": round(t2 - t1, 1)}
    shrunk = search.search(model, aset, search.SearchConfig(op, task=env_id, budget=budget, seed=seed)).shrunk
    if shrunk is not None:
        boundary = search.bisect_boundary(shrunk.intervention, search.replay_for(aset, plans=True))
        row |= {"shrunk": shrunk.intervention.params, "boundary": boundary.minimal,
                "bracket": [boundary.succeeding, boundary.minimal],
                "shrunk_minus_boundary_steps": grid_steps(shrunk.intervention.params) - grid_steps(boundary.minimal),
                "shrunk_ray_steps": grid_steps(shrunk.intervention.params)}
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--budget", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--json", default=None)
    args = p.parse_args()
    aset = audit_set.load(audit_set.REFERENCE_SET, verify=False)
    results = {}
    for spec in args.models.split(","):
        model = load_model(spec)
        rows = [run_case(model, aset, env_id, op, args.budget, args.seed) for env_id, op in CASES]
        results[spec] = rows
        print(f"\n{spec}  (budget {args.budget} simulator calls per strategy and case)")
        print(f"{'case':<36}{'hyp':>5}{'rand':>6}  {'shrunk λ':<22}{'boundary λ':<22}{'Δsteps':>7}")
        for r in rows:
            case = f"{r['task']} {r['operator']}"
            shrunk = json.dumps(r.get("shrunk", "-"))
            bound = json.dumps(r.get("boundary", "-"))
            print(f"{case:<36}{r['hypothesis_found']:>5}{r['random_found']:>6}  {shrunk:<22}{bound:<22}"
                  f"{r.get('shrunk_minus_boundary_steps', '-'):>7}")
        hyp, rnd = sum(r["hypothesis_found"] for r in rows), sum(r["random_found"] for r in rows)
        ratio = f"{hyp / rnd:.2f}" if rnd else "n/a (random found none)"
        print(f"total: hypothesis {hyp}, random {rnd}; ratio hypothesis/random = {ratio}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
