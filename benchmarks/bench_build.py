"""Build throughput: `wmaudit build` simulator steps/s vs a bare env.step loop, and 2 workers vs 1.

Everything is measured side by side in one run (the machine is shared and noisy):
  python benchmarks/bench_build.py [--task StackCube-v1] [--bases 12]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from worldmodel_audit.core.threads import limit_threads
from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.sim.simulator import Simulator
from worldmodel_audit.tasks import get_task


def bare_steps_per_second(env_id: str, steps: int) -> float:
    """A bare env.step loop with zero actions, a reset every horizon (no recording)."""
    sim = Simulator(get_task(env_id))
    env = sim.env
    action = np.zeros(4, np.float32)
    env.reset(seed=0)
    start = time.perf_counter()
    for t in range(steps):
        if t % 50 == 0:
            env.reset(seed=t // 50)
        env.step(action)
    rate = steps / (time.perf_counter() - start)
    sim.close()
    return rate


def build_steps_per_second(env_id: str, bases: int, workers: int) -> tuple[float, float]:
    out = Path(tempfile.mkdtemp(prefix="wmaudit-bench-")) / "set"
    builder = Builder(BuildConfig(tasks=(env_id,), bases_per_task=bases), out, workers=workers, progress=False)
    builder.run()
    shutil.rmtree(out.parent, ignore_errors=True)
    return builder.stats.steps_per_second, builder.stats.seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="StackCube-v1")
    p.add_argument("--bases", type=int, default=12)
    p.add_argument("--bare-steps", type=int, default=3000)
    args = p.parse_args()
    limit_threads()  # as in build workers
    print(f"machine: {platform.machine()} {platform.processor() or ''}, task {args.task}, {args.bases} bases")
    bare_before = bare_steps_per_second(args.task, args.bare_steps)
    w1, t1 = build_steps_per_second(args.task, args.bases, workers=1)
    w2, t2 = build_steps_per_second(args.task, args.bases, workers=2)
    bare_after = bare_steps_per_second(args.task, args.bare_steps)
    bare = (bare_before + bare_after) / 2
    print(f"bare env.step loop        : {bare:7.1f} steps/s (before {bare_before:.1f}, after {bare_after:.1f})")
    print(f"wmaudit build --workers 1 : {w1:7.1f} steps/s ({t1:.1f} s)")
    print(f"wmaudit build --workers 2 : {w2:7.1f} steps/s ({t2:.1f} s)")
    print(f"ratio build(w1) / bare    : {w1 / bare:.3f}   (target >= 0.85)")
    print(f"ratio build(w2) / build(w1): {w2 / w1:.3f}   (target >= 1.7)")


if __name__ == "__main__":
    main()
