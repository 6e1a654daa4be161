"""Replay as a function: what search, corpus rechecks and regression tests call to verify an action sequence."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from worldmodel_audit.sim.pool import batch_size, simulator_for
from worldmodel_audit.sim.rollout import Rollout

Replay = Callable[[str, int, np.ndarray], Rollout]


class SimulatorReplay:
    """Replays through this process's simulators: single calls on a one-env simulator, `many` in batches of
    `num_envs` (on the GPU backend; the CPU backend always runs one env)."""

    def __init__(self, backend: str = "cpu", num_envs: int | None = None):
        self.backend, self.num_envs = backend, batch_size(backend, num_envs)

    def __call__(self, env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        return simulator_for(env_id, self.backend).replay(seed, actions)

    def many(self, env_id: str, seeds: list[int], actions: list[np.ndarray]) -> list[Rollout]:
        return simulator_for(env_id, self.backend, self.num_envs).replay_many(seeds, actions)


def simulator_replay(backend: str = "cpu", num_envs: int | None = None) -> Replay:
    """Replay through this process's one env per task (created on first use)."""
    return SimulatorReplay(backend, num_envs)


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
