"""ManiSkill's own replay tool on a copy of one task's trajectory pair: how the tests check that a set's files are
ManiSkill trajectories its tool replays (the shipped set, a converted set, a mined set)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path


def run_replay_tool(set_dir: Path, env_id: str, out: Path, count: int) -> subprocess.CompletedProcess:
    """Copy `<env_id>.h5` and `.json` of `set_dir` into `out` and replay the first `count` episodes there with
    `mani_skill.trajectory.replay_trajectory` on CPU physics, saving what it replays beside them
    (`<env_id>.state.<control mode>.physx_cpu.h5`)."""
    for suffix in (".h5", ".json"):
        shutil.copy(Path(set_dir) / f"{env_id}{suffix}", out)
    cmd = [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(out / f"{env_id}.h5"),
           "-b", "physx_cpu", "--save-traj", "--allow-failure", "--count", str(count)]
    return subprocess.run(cmd, capture_output=True, text=True)
