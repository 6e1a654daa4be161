"""Replay one task file of the shipped set with ManiSkill's own replay tool and compare labels.

  python benchmarks/replay_shipped_set.py [--task PushCube-v1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

from worldmodel_audit.dataset.format import REFERENCE_SET


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="PushCube-v1")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="wmaudit-replay-"))
    for suffix in (".h5", ".json"):
        shutil.copy(REFERENCE_SET / f"{args.task}{suffix}", tmp)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                    str(tmp / f"{args.task}.h5"), "-b", "physx_cpu", "--save-traj", "--allow-failure"],
                   check=True, capture_output=True)
    seconds = time.perf_counter() - start
    episodes = json.loads((tmp / f"{args.task}.json").read_text())["episodes"]
    with h5py.File(tmp / f"{args.task}.state.pd_ee_delta_pos.physx_cpu.h5") as f:
        agree = sum(bool(f[f"traj_{i}/success"][-1]) == ep["success"] for i, ep in enumerate(episodes))
    print(f"{args.task}: ManiSkill replay_trajectory replayed {len(episodes)} episodes in {seconds:.0f} s; "
          f"success labels agree on {agree}/{len(episodes)}")
    shutil.rmtree(tmp)
    sys.exit(0 if agree == len(episodes) else 1)


if __name__ == "__main__":
    main()
