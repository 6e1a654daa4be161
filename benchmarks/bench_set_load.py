"""Reading the shipped set's trajectory arrays, side by side in one run: h5py's high-level calls (each member looked
up, its link, storage and size checked, `Dataset[()]`) against `dataset.hdf5`'s low-level reads with the same
checks, for what a load without verification reads (`actions`, `obs`) and for what a verifying load reads (every
array); and `format.load` itself, stamped and unverified.

  python benchmarks/bench_set_load.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import h5py

from worldmodel_audit.dataset import hdf5
from worldmodel_audit.dataset.format import REFERENCE_SET, load
from worldmodel_audit.dataset.reading import read_json

CORE = ("actions", "obs", "source_actions")


def high_level_core(group: h5py.Group, where: str) -> dict:
    names = [n for n in CORE if n in group]
    return {n: hdf5.read_dataset(hdf5.member(group, n, where), f"{where}/{n}") for n in names}


def high_level_all(group: h5py.Group, where: str, prefix: str = "") -> dict:
    out = {}
    for key in group:
        item = hdf5.member(group, key, where)
        if isinstance(item, h5py.Group):
            out |= high_level_all(item, f"{where}/{key}", f"{prefix}{key}/")
        else:
            out[f"{prefix}{key}"] = hdf5.read_dataset(item, f"{where}/{key}")
    return out


def every_trajectory(read: Callable[[h5py.Group, str], dict]) -> int:
    """Read every trajectory of the shipped set with `read`; the number of arrays read."""
    manifest, count = read_json(REFERENCE_SET / "manifest.json"), 0
    for entry in manifest["files"].values():
        with h5py.File(REFERENCE_SET / entry["h5"], "r") as f:
            for key in f:
                count += len(read(f[key], key))
    return count


def cpu_seconds(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    repeats = parser.parse_args().repeats
    pairs = {"core arrays (a load without verification)": (high_level_core,
                                                            lambda g, w: hdf5.read_present(g, CORE, w)),
             "every array (a verifying load)": (high_level_all, lambda g, w: dict(hdf5.read_group(g, w)))}
    for what, (old, new) in pairs.items():
        assert every_trajectory(old) == every_trajectory(new)
        t_old, t_new = cpu_seconds(lambda o=old: every_trajectory(o), repeats), cpu_seconds(
            lambda n=new: every_trajectory(n), repeats)
        print(f"{what}: high-level {t_old:.3f} s CPU, low-level {t_new:.3f} s CPU, ratio {t_old / t_new:.2f}x")
    print(f"format.load(reference, verify=False): {cpu_seconds(lambda: load(REFERENCE_SET, verify=False), repeats):.3f}"
          f" s CPU (median of {repeats})")


if __name__ == "__main__":
    main()
