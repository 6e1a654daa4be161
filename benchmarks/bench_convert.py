"""Convert the shipped set to other control modes, each branch re-verified, against `wmaudit verify` of the same set.

  python benchmarks/bench_convert.py [--modes pd_joint_pos pd_joint_delta_pos pd_ee_delta_pose] [--workers 1]
                                     [--json convert.json] [--keep DIR]

The baseline is `verify` (what `wmaudit verify` runs) on the shipped set, timed before and after the first
conversion in the same process, so the ratio compares like with like on a shared machine. Each conversion replays
every branch once in its mode and writes the converted set; its label agreement per family is printed too.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from worldmodel_audit.core.defaults import CONVERSION_MODES
from worldmodel_audit.dataset.convert import convert
from worldmodel_audit.dataset.format import REFERENCE_SET, load
from worldmodel_audit.dataset.summary import summary_json
from worldmodel_audit.dataset.verify import verify
from worldmodel_audit.sim.simulator import _maniskill


def timed_verify(workers: int) -> dict[str, Any]:
    aset, start = load(REFERENCE_SET), time.perf_counter()
    result = verify(aset, workers=workers, progress=False)
    return {"seconds": time.perf_counter() - start, "branches": result.total,
            "label_agreement": result.label_agreement, "data_agreement": result.data_agreement}


def timed_convert(mode: str, out: Path, workers: int) -> dict[str, Any]:
    aset, start = load(REFERENCE_SET), time.perf_counter()
    path, conv = convert(aset, mode, out / mode, workers=workers, progress=False)
    seconds = time.perf_counter() - start
    converted = load(path)
    table = {k: v for k, v in summary_json(converted).items() if k not in ("path", "per_operator")}
    record = converted.manifest["conversion"]
    return {"seconds": seconds, **record["branches"], "kept_fraction": conv.fraction(conv.kept),
            "per_family": record["per_family"], "table2": table}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--modes", nargs="+", default=list(CONVERSION_MODES), choices=CONVERSION_MODES)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", default=None, help="also write every figure here")
    p.add_argument("--keep", default=None, help="write the converted sets here (default: a temp folder, removed)")
    args = p.parse_args()
    _maniskill()  # the import (≈ 3 s) is outside every clock
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="wmaudit-bench-convert-"))
    try:
        before = timed_verify(args.workers)
        print(f"verify (before): {before['seconds']:.1f} s for {before['branches']} branches", flush=True)
        runs = {args.modes[0]: timed_convert(args.modes[0], out, args.workers)}
        print(f"convert {args.modes[0]}: {runs[args.modes[0]]['seconds']:.1f} s", flush=True)
        after = timed_verify(args.workers)
        print(f"verify (after): {after['seconds']:.1f} s", flush=True)
        for mode in args.modes[1:]:
            runs[mode] = timed_convert(mode, out, args.workers)
            print(f"convert {mode}: {runs[mode]['seconds']:.1f} s", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)
    baseline = (before["seconds"] + after["seconds"]) / 2
    first = args.modes[0]
    print(f"\n| | seconds | / verify |\n|---|---|---|\n| `wmaudit verify` (mean of before and after) | "
          f"{baseline:.1f} | 1.00 |")
    print(f"| convert + re-verify to {first} | {runs[first]['seconds']:.1f} | "
          f"**{runs[first]['seconds'] / baseline:.2f}** |")
    print("\n| mode | kept | label agreement | bitwise (kept) | seconds |\n|---|---|---|---|---|")
    for mode, r in runs.items():
        print(f"| {mode} | {r['kept']}/{r['replayed']} ({r['kept_fraction']:.1%}) | {r['label_agreement']:.1%} | "
              f"{r['bitwise']} | {r['seconds']:.0f} |")
    families = sorted({f for r in runs.values() for f in r["per_family"]})
    print("\n| family | " + " | ".join(runs) + " |\n|---|" + "---|" * len(runs))
    for f in families:
        cells = [f"{r['per_family'][f]['label_agreement']:.1%} ({r['per_family'][f]['kept']}/"
                 f"{r['per_family'][f]['replayed']} kept)" for r in runs.values()]
        print(f"| {f} | " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"verify": [before, after], "convert": runs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
