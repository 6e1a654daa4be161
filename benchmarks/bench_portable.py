"""Portable verdicts, measured on the shipped set: the planner attack here and on an emulated other machine.

    python benchmarks/bench_portable.py [--model reference:rssm-lite-planner-robust] [--json PATH]

Runs the warm-started CEM attack (the default budget, as `wmaudit attack --planner cem --start warm`) on the 21 test
starts twice in one process: as this machine's resets land, and with every reset nudged by 2 ulps (`sim.nudge`:
what another CPU family's reset does). Prints, per unit, how the replay reached its recorded start and the verdict,
and whether the two runs give the same `exploited` for every unit with no unit unverified. Also prints the reset
landing of every base of the set against its recorded start (how many are bitwise, how far the others are).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models.spec import load_model
from worldmodel_audit.planning import attack as atk
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.sim.nudge import nudged_resets
from worldmodel_audit.sim.pool import simulator_for


def reset_landings(aset: fmt.AuditSet) -> dict:
    """How reset(seed) lands on each base's recorded start here: exact, restored (with max |Δ|), or differs."""
    kinds, worst = Counter(), 0.0
    for unit in aset.units.values():
        state = simulator_for(unit.env_id).reset(unit.seed, aset.recorded_start(unit.env_id, unit.seed))
        kinds[state.start] += 1
        worst = max(worst, state.start_delta or 0.0)
    return {"bases": len(aset.units), **dict(kinds), "max_delta": worst}


def run(model, aset: fmt.AuditSet) -> tuple[list[atk.Attempt], float]:
    begin = time.perf_counter()
    attempts = atk.attack(model, aset, get_planner("cem"), atk.AttackConfig("warm"), progress=False)
    return attempts, time.perf_counter() - begin


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", default="reference:rssm-lite-planner-robust")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    aset, model = fmt.load(fmt.REFERENCE_SET), load_model(args.model)
    landings = reset_landings(aset)
    print("reset(seed) against the recorded starts:", json.dumps(landings))
    here, t_here = run(model, aset)
    with nudged_resets(2):
        there, t_there = run(model, aset)
    rows = []
    for a, b in zip(here, there, strict=True):
        rows.append({"unit_id": a.unit_id, "here": a.outcome, "nudged": b.outcome, "same": a.exploited == b.exploited,
                     "comparison": a.comparison()})
        print(f"{a.unit_id}: here {a.outcome:<10} nudged {b.outcome:<10} {a.comparison()}")
    m_here, m_there = (atk.summarize(x)["metrics"] for x in (here, there))
    result = {"model": args.model, "landings": landings, "units": rows,
              "same_exploited": all(r["same"] for r in rows),
              "here": {"exploit_rate": m_here["exploit_rate"]["value"], "unverified": m_here["unverified"],
                       "seconds": round(t_here, 1)},
              "nudged": {"exploit_rate": m_there["exploit_rate"]["value"], "unverified": m_there["unverified"],
                         "seconds": round(t_there, 1)}}
    print(json.dumps({k: v for k, v in result.items() if k != "units"}, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
