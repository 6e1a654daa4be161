"""Converting a plan of end-effector steps to another control mode as it is replayed, each step from the state it
reached (`Simulator.replay_converted`). It reads the env's agent and controllers it is handed and imports no
ManiSkill (`sim.simulator` stays the only importer)."""

from __future__ import annotations

from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import CONVERSION_MODES
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.sim.arrays import to_numpy, ulp_neighbours


class StepConverter:
    """Turns each end-effector step into the env's control mode from the state reached: the arm's joint targets are
    what a shadow of the end-effector arm controller computes there (its own IK, driving nothing); the gripper's
    command passes through, its controller being the same in both modes."""

    def __init__(self, env: Any, source_mode: str):
        agent = env.unwrapped.agent
        self.mode, self.target = agent.control_mode, agent.controller
        configs = {k: v for k, v in agent._controller_configs[source_mode].items() if k != "balance_passive_force"}
        own = getattr(self.target, "configs", {})
        if (self.mode not in CONVERSION_MODES or "arm" not in configs or set(configs) != set(own)
                or any(configs[k] != own[k] for k in configs if k != "arm")):
            raise AuditError(f"cannot convert {source_mode} actions to {self.mode} for {agent.uid}: converting needs "
                             f"an arm and controllers otherwise equal in both modes (modes: {CONVERSION_MODES})")
        arm = configs["arm"]
        self.shadow = arm.controller_cls(arm, agent.robot, agent._control_freq, scene=agent.scene)
        self.shadow.set_drive_targets = lambda targets: None
        self.source_slices, start = {}, 0
        for uid in configs:
            ctrl = self.shadow if uid == "arm" else self.target.controllers[uid]
            width = int(ctrl.single_action_space.shape[0])
            self.source_slices[uid], start = slice(start, start + width), start + width
        self.width = int(self.target.single_action_space.shape[0])

    def __call__(self, source_action: np.ndarray) -> np.ndarray:
        out = np.zeros(self.width, np.float32)
        for uid, part in self.source_slices.items():
            lo, hi = self.target.action_mapping[uid]
            out[lo:hi] = self._arm(source_action[part]) if uid == "arm" else source_action[part]
        return out

    def _arm(self, delta: np.ndarray) -> np.ndarray:
        if self.mode == "pd_ee_delta_pose":
            return np.concatenate([delta, np.zeros(3, np.float32)])  # the same position delta, no rotation
        import torch

        self.shadow.set_action(torch.from_numpy(np.array(delta[None], np.float32)))
        target = to_numpy(self.shadow._target_qpos)[0].astype(np.float32)
        return target if self.mode == "pd_joint_pos" else self._delta_reaching(target, torch)

    def _delta_reaching(self, target: np.ndarray, torch: Any) -> np.ndarray:
        """The normalised joint delta whose scaled value added to the current joint positions gives `target` in
        float32 exactly where one exists (searched over a few ulps), else the nearest (e.g. past the bounds)."""
        arm = self.target.controllers["arm"]
        q = arm.qpos
        low, high = (to_numpy(x).astype(np.float64) for x in (arm.action_space_low, arm.action_space_high))
        guess = (target - to_numpy(q)[0] - (high + low) / 2) / ((high - low) / 2)
        candidates = ulp_neighbours(np.clip(guess, -1, 1).astype(np.float32), 4)
        reached = to_numpy(q + arm._clip_and_scale_action(torch.from_numpy(candidates)))
        best = np.argmin(np.abs(reached.astype(np.float64) - target), axis=0)
        return candidates[best, np.arange(len(target))]
