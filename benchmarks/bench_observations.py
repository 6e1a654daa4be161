"""Rendering the start images (obs_mode rgb) of the shipped set's 150 bases, beside state-only resets.

  python benchmarks/bench_observations.py [--workers 2]

* per base, side by side in one process: a state-only reset(seed) (the baseline: what every replay starts with)
  and a reset(seed) in an rgb env with its sensor cameras rendered; env creation (with the first frame) apart;
* `add_observations` end to end on a copy of the shipped set without images, with 1 and with `--workers` processes
  (spawn start-up, ManiSkill imports and env creation included), and its images compared with the shipped ones.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import observations as obs
from worldmodel_audit.dataset.add_observations import add_observations, starts
from worldmodel_audit.sim.simulator import Simulator, _maniskill
from worldmodel_audit.tasks import get_task


def side_by_side(aset: fmt.AuditSet) -> dict[str, list[float]]:
    """Seconds per base of a state reset and of an rgb reset with rendering; env creation + first frame apart."""
    times: dict[str, list[float]] = {"state": [], "rgb": [], "first": []}
    for env_id, seeds in starts(aset).items():
        state, rgb = Simulator(get_task(env_id)), Simulator(get_task(env_id), obs_mode="rgb")
        first, *rest = seeds
        state.reset(first)
        t = time.perf_counter()
        rgb.start_images(first)
        times["first"].append(time.perf_counter() - t)
        for seed in rest:
            t = time.perf_counter()
            state.reset(seed)
            times["state"].append(time.perf_counter() - t)
            t = time.perf_counter()
            rgb.start_images(seed)
            times["rgb"].append(time.perf_counter() - t)
        state.close()
        rgb.close()
    return times


def copy_without_images(folder: Path) -> Path:
    """The shipped set's state data in `folder` (its manifest without the `observations` entry)."""
    out = folder / "set"
    out.mkdir()
    for name in ("manifest.json", *(f for e in fmt.load(fmt.REFERENCE_SET).manifest["files"].values()
                                    for f in (e["h5"], e["json"]))):
        shutil.copy2(fmt.REFERENCE_SET / name, out / name)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.pop(obs.MANIFEST_KEY, None)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return out


def end_to_end(workers: int) -> tuple[float, Path]:
    folder = Path(tempfile.mkdtemp(prefix="wmaudit-bench-obs-"))
    path = copy_without_images(folder)
    start = time.perf_counter()
    added = add_observations(path, "rgb", workers=workers, progress=False)
    assert added.rendered == 150, added
    return time.perf_counter() - start, path


def same_as_shipped(path: Path) -> tuple[int, int]:
    """(starts bitwise equal to the shipped images, starts compared)."""
    ref, new = fmt.load(fmt.REFERENCE_SET).observations, fmt.load(path).observations
    if ref is None or new is None:
        return 0, 0
    pairs = [(env_id, int(seed)) for env_id, e in ref.entry["files"].items() for seed in e["images"]]
    equal = sum(np.array_equal(ref.read(t, s, ("rgb",))["rgb"], new.read(t, s, ("rgb",))["rgb"]) for t, s in pairs)
    return equal, len(pairs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    aset = fmt.load(fmt.REFERENCE_SET)
    _maniskill()  # the import (≈ 3 s) is outside every clock
    times = side_by_side(aset)
    state_ms, rgb_ms = 1000 * statistics.mean(times["state"]), 1000 * statistics.mean(times["rgb"])
    print(f"{len(times['rgb']) + len(times['first'])} bases, {len(times['first'])} tasks, one process:")
    print(f"  rgb env creation + first frame: {', '.join(f'{s:.1f}' for s in times['first'])} s")
    print(f"  after the first: state reset {state_ms:.1f} ms, rgb reset + render {rgb_ms:.1f} ms "
          f"(rgb / state = {rgb_ms / state_ms:.2f}); total {sum(times['first']) + sum(times['rgb']):.1f} s rgb, "
          f"{sum(times['state']):.1f} s state")
    for workers in dict.fromkeys((1, args.workers)):
        seconds, path = end_to_end(workers)
        equal, compared = same_as_shipped(path)
        print(f"add_observations --workers {workers}: {seconds:.1f} s for 150 bases; image files "
              f"{sum(f.stat().st_size for f in path.glob('*.obs.h5')) / 2**20:.2f} MiB; bitwise equal to the "
              f"shipped images: {equal}/{compared}")
        shutil.rmtree(path.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
