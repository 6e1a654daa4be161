"""Build throughput (simulator steps/s) on the local process pool vs a local Ray instance, both with 2 CPUs.

    python benchmarks/bench_executor.py [--bases 6] [--tasks PickCube-v1 PushCube-v1]

Both builds run the same jobs into fresh folders, one after the other in this process, and must give the same
content hash; the ratio is Ray's throughput over the pool's (the engine's overhead). Ray's start-up is timed
inside its build, as a user would pay it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.dataset.format import load


def run(config: BuildConfig, out: Path, executor: str, workers: int) -> tuple[float, str]:
    builder = Builder(config, out, workers=workers, progress=False, executor=executor)
    builder.run()
    return builder.stats.steps_per_second, load(out, verify=False).content_hash


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--bases", type=int, default=6)
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "PushCube-v1"])
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    config = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases)
    with tempfile.TemporaryDirectory() as tmp:
        pool, h_pool = run(config, Path(tmp) / "pool", "local", args.workers)
        ray, h_ray = run(config, Path(tmp) / "ray", "ray", args.workers)
    print(f"{args.bases} bases of {', '.join(args.tasks)}, {args.workers} CPUs")
    print(f"process pool: {pool:.0f} steps/s   ray: {ray:.0f} steps/s   ray/pool = {ray / pool:.2f}")
    print(f"same content hash: {h_pool == h_ray} ({h_pool[:16]})")


if __name__ == "__main__":
    main()
