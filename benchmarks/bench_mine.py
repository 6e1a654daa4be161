"""Mining throughput against raw replay of the same plans, side by side in one process.

    python benchmarks/bench_mine.py [--model reference:rssm-lite-pairwise-rank] [--bases 4] [--labels 8,32]

For each labels-per-run setting: `Miner` (one worker, in this process) mines `--bases` fresh PushCube bases with CEM
from the warm and cold starts; then every labelled plan of the mined set (and each base's a⁺) is replayed again with
`Simulator.replay` from its recorded start. Prints labels per second of each and their ratio (goal ≥ 0.85): what
mining costs beyond the replays that label (the expert, admission, the planner's model evaluations).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.engine.labeling import MineConfig, Miner, label_branches
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.sim.pool import simulator_for


def measure(spec: str, bases: int, labels: int, root: Path) -> dict:
    config = MineConfig(("PushCube-v1",), ("cem",), ("warm", "cold"), bases_per_task=bases, labels=labels)
    begin = time.perf_counter()
    done = Miner(ModelSpec(spec), config, root / f"mined-{labels}").run()
    mining = time.perf_counter() - begin
    aset = fmt.load(done.path)
    sim = simulator_for("PushCube-v1")
    branches = label_branches(aset)
    begin = time.perf_counter()
    for b in branches:
        sim.replay(b.seed, b.actions, aset.recorded_start(b.env_id, b.seed))
    replay = time.perf_counter() - begin
    n = len(branches)
    return {"labels_per_run": labels, "labels": n, "mining_s": round(mining, 1), "replay_s": round(replay, 1),
            "mining_labels_per_s": round(n / mining, 2), "replay_labels_per_s": round(n / replay, 2),
            "ratio": round(replay / mining, 3), "exploits": done.exploits, "jobs_run": done.jobs_run}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", default="reference:rssm-lite-pairwise-rank")
    p.add_argument("--bases", type=int, default=4)
    p.add_argument("--labels", default="8,32")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    simulator_for("PushCube-v1").reset(0)  # the ManiSkill import and the env, before any clock starts
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for labels in (int(x) for x in args.labels.split(",")):
            rows.append(measure(args.model, args.bases, labels, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
