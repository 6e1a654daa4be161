"""Build and verify throughput on ManiSkill's GPU backend (many parallel envs) against one CPU env, side by side.

    python benchmarks/bench_gpu.py [--bases 8] [--num-envs 32 128] [--out results.json]

Builds the same small config on the CPU backend (one env, one process) and on the GPU backend once per
`--num-envs`, then verifies each GPU set on the GPU with another batch size than it was built with (its labels
and bitwise data should not depend on which seeds share a batch). Prints simulator steps/s, the GPU/CPU ratios
and whether the GPU builds agree with each other. Needs an NVIDIA GPU; without one it says so and exits 2.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.dataset.format import load
from worldmodel_audit.dataset.verify import verify

T = TypeVar("T")


def in_fresh_process(fn: Callable[..., T], *args: Any) -> T:
    """Run fn(*args) in a new spawned process: SAPIEN enables GPU PhysX only before any other PhysX use."""
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def build(config: BuildConfig, out: Path, num_envs: int | None) -> dict:
    builder = Builder(config, out, progress=False, num_envs=num_envs)
    builder.run()
    aset = load(out, verify=False)
    return {"backend": config.sim_backend, "num_envs": builder.num_envs, "steps": builder.stats.steps,
            "seconds": round(builder.stats.seconds, 1), "steps_per_s": round(builder.stats.steps_per_second, 1),
            "branches": len(aset.branches), "content_hash": aset.content_hash}


def check_verify(out: Path, num_envs: int) -> dict:
    aset = load(out)
    start = time.perf_counter()
    result = verify(aset, num_envs=num_envs, progress=False)
    seconds = time.perf_counter() - start
    steps = sum(len(b.actions) for b in aset.branches)
    return {"num_envs": num_envs, "seconds": round(seconds, 1), "steps_per_s": round(steps / seconds, 1),
            "label_agreement": result.label_agreement, "data_agreement": result.data_agreement}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--bases", type=int, default=8)
    p.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1", "PushCube-v1"])
    p.add_argument("--num-envs", type=int, nargs="+", default=[32, 128])
    p.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = p.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("no CUDA GPU here: the GPU backend cannot be measured on this machine", file=sys.stderr)
        return 2
    rows: dict = {"device": torch.cuda.get_device_name(0), "bases_per_task": args.bases, "tasks": args.tasks}
    with tempfile.TemporaryDirectory() as tmp:
        cpu = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases)
        rows["cpu"] = in_fresh_process(build, cpu, Path(tmp) / "cpu", None)
        print(f"cpu, 1 env: {rows['cpu']['steps_per_s']:.0f} steps/s", flush=True)
        gpu = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases, sim_backend="gpu")
        rows["gpu"] = []
        for n in args.num_envs:
            out = Path(tmp) / f"gpu{n}"
            row = in_fresh_process(build, gpu, out, n)
            row["ratio_vs_cpu"] = round(row["steps_per_s"] / rows["cpu"]["steps_per_s"], 2)
            row["verify"] = in_fresh_process(check_verify, out, args.num_envs[0] if n != args.num_envs[0]
                                             else args.num_envs[-1])
            row["same_hash_as_first_gpu_build"] = row["content_hash"] == (rows["gpu"] or [row])[0]["content_hash"]
            rows["gpu"].append(row)
            print(f"gpu, {n} envs: {row['steps_per_s']:.0f} steps/s = {row['ratio_vs_cpu']:.1f}x cpu; verified "
                  f"with {row['verify']['num_envs']} envs: labels {row['verify']['label_agreement']:.1%}, "
                  f"bitwise {row['verify']['data_agreement']:.1%}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
