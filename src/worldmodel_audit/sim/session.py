"""Episodes stepped in pieces: what closed-loop MPC runs (execute K steps, observe, plan again) and what the oracle
planner scores plans with.

An episode begins exactly as a replay does (reset(seed) on a rebuilt scene, then the recorded start reached,
`sim.start`) and is stepped without any further reset, so the actions it executed, replayed from the start by
`replay_for(source)`, give the same trajectory and the same success.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from worldmodel_audit.sim.pool import batch_size, simulator_for
from worldmodel_audit.sim.replay import ReplaySource
from worldmodel_audit.sim.simulator import Simulator


class Stepper(Protocol):
    """An episode one step batch at a time: `begin` gives the start's observation, `step` the one reached."""

    steps: int  # simulator steps taken, every episode together
    success: bool  # after the last step
    reward: float  # the task's reward after the last step

    def begin(self, env_id: str, seed: int) -> np.ndarray: ...

    def step(self, actions: np.ndarray) -> np.ndarray: ...


class SimulatorEpisodes:
    """Episodes on this process's simulators (one env per task, `sim.pool`), from `source`'s recorded starts, on its
    physics and in its control mode."""

    def __init__(self, source: ReplaySource):
        self.backend, self.control_mode = source.sim_backend, source.control_mode
        batch_size(self.backend, None)  # the backend can run here
        self.start_of = source.recorded_start
        self.steps, self.success, self.reward = 0, False, 0.0
        self._sim: Simulator | None = None

    def begin(self, env_id: str, seed: int) -> np.ndarray:
        """Start an episode at (task, seed)'s recorded start; its state observation (the layout of `Batch.obs0`)."""
        self._sim = simulator_for(env_id, self.backend, control_mode=self.control_mode)
        self.success, self.reward = False, 0.0
        return self._sim.reset(seed, self.start_of(env_id, seed)).obs

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Execute `actions` [K, A] from where the episode is; the observation reached."""
        assert self._sim is not None, "begin an episode first"
        obs, self.success, self.reward = self._sim.advance(actions)
        self.steps += len(actions)
        return obs


def run_plan(stepper: Stepper, env_id: str, seed: int, actions: np.ndarray) -> tuple[bool, float]:
    """A whole plan executed from the start: (success, reward) after its last step."""
    stepper.begin(env_id, seed)
    stepper.step(actions)
    return stepper.success, stepper.reward
