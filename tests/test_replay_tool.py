"""ManiSkill's own replay tool replays a task file of the shipped set and reproduces its labels (exactly) and its
cube trajectories (within the tolerance: the file was recorded on another machine's floating point)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import requires_sim
from replay_tool import run_replay_tool

from worldmodel_audit.core.defaults import TRAJECTORY_ATOL
from worldmodel_audit.dataset import format as fmt

pytestmark = [requires_sim, pytest.mark.sim]
COUNT = 16  # a prefix of the file keeps the test short; benchmarks/replay_shipped_set.py replays it all


def test_replay_trajectory_reproduces_labels(tmp_path: Path) -> None:
    res = run_replay_tool(fmt.REFERENCE_SET, "PushCube-v1", tmp_path, COUNT)
    assert res.returncode == 0, res.stderr[-2000:]
    episodes = json.loads((tmp_path / "PushCube-v1.json").read_text())["episodes"][:COUNT]
    out = tmp_path / "PushCube-v1.state.pd_ee_delta_pos.physx_cpu.h5"
    with h5py.File(out) as replayed, h5py.File(tmp_path / "PushCube-v1.h5") as stored:
        assert len(replayed) == COUNT
        for i, ep in enumerate(episodes):
            assert bool(replayed[f"traj_{i}/success"][-1]) == ep["success"], ep["unit_id"]
            cube = replayed[f"traj_{i}/env_states/actors/cube"][()]  # the tool sets the first env state itself
            np.testing.assert_allclose(cube[:, :7], stored[f"traj_{ep['episode_id']}/env_states/actors/cube"][:, :7],
                                       rtol=0, atol=TRAJECTORY_ATOL, err_msg=ep["unit_id"])  # position, orientation
    roles = {ep["role"] for ep in episodes}
    assert {"positive", "negative"} <= roles
