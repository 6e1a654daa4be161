"""Replay as a function: what search, corpus rechecks and regression tests call to verify an action sequence."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from worldmodel_audit.sim.pool import batch_size, simulator_for
from worldmodel_audit.sim.rollout import Rollout

Replay = Callable[[str, int, np.ndarray], Rollout]


class SimulatorReplay:
    """Replays through this process's simulators: single calls on a one-env simulator, `many` in batches of
    `num_envs` (on the GPU backend; the CPU backend always runs one env). `control_mode`: a converted set's mode
    (None: each task's own)."""

    def __init__(self, backend: str = "cpu", num_envs: int | None = None, control_mode: str | None = None):
        self.backend, self.num_envs, self.control_mode = backend, batch_size(backend, num_envs), control_mode

    def __call__(self, env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        return simulator_for(env_id, self.backend, control_mode=self.control_mode).replay(seed, actions)

    def many(self, env_id: str, seeds: list[int], actions: list[np.ndarray]) -> list[Rollout]:
        sim = simulator_for(env_id, self.backend, self.num_envs, control_mode=self.control_mode)
        return sim.replay_many(seeds, actions)


class ConvertingReplay:
    """Replays plans of the tasks' own control mode (end-effector plans, what operators edit) in `control_mode`,
    each step converted from the state reached; a rollout's `actions` are the converted plan, `source_actions` the
    given one."""

    def __init__(self, control_mode: str, backend: str = "cpu"):
        self.backend, self.control_mode = backend, control_mode
        batch_size(backend, None)

    def __call__(self, env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        return simulator_for(env_id, self.backend, control_mode=self.control_mode).replay_converted(seed, actions)


def simulator_replay(backend: str = "cpu", num_envs: int | None = None, control_mode: str | None = None) -> Replay:
    """Replay through this process's one env per task (created on first use), in `control_mode` (None: the
    task's own)."""
    return SimulatorReplay(backend, num_envs, control_mode)


def plan_replay(backend: str = "cpu", control_mode: str | None = None) -> Replay:
    """Replay of plans in the tasks' own mode, converted to `control_mode` where a set was converted: what the
    operator search verifies its edited plans with."""
    return ConvertingReplay(control_mode, backend) if control_mode else simulator_replay(backend)


def remembering(replay: Replay) -> Replay:
    """`replay`, replaying each (task, seed, actions) once: later calls return the first rollout (replays are
    deterministic), for code that verifies a plan and then stores its rollout."""
    seen: dict[tuple[str, int, bytes], Rollout] = {}

    def call(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        key = (env_id, int(seed), np.ascontiguousarray(actions, np.float32).tobytes())
        if key not in seen:
            seen[key] = replay(env_id, seed, actions)
        return seen[key]

    return call
