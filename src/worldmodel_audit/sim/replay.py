"""Replay as a function: what search, attacks, corpus rechecks and regression tests call to verify an action sequence.

Every replay is built by one constructor, `replay_for(source)`, from what it replays: an audit set, a
counterexample, or their plain-value stand-in `Starts` (for worker processes). The source says which physics its
labels came from, which control mode its actions are in, and where each seed's episode started
(`recorded_start`), so every replay begins at the recorded start on any machine (`sim.start`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from worldmodel_audit.sim.pool import batch_size, simulator_for
from worldmodel_audit.sim.rollout import Rollout
from worldmodel_audit.sim.simulator import Simulator
from worldmodel_audit.sim.start import RecordedStart

Replay = Callable[[str, int, np.ndarray], Rollout]


class ReplaySource(Protocol):
    """What a replay is built from: the physics and control mode of a source's labels, and its recorded starts."""

    @property
    def sim_backend(self) -> str: ...

    @property
    def control_mode(self) -> str | None: ...

    def recorded_start(self, env_id: str, seed: int) -> RecordedStart | None: ...


@dataclass(frozen=True)
class Starts:
    """A `ReplaySource` of plain values: what an executor ships to a worker instead of the set itself."""

    sim_backend: str = "cpu"
    control_mode: str | None = None
    starts: Mapping[tuple[str, int], RecordedStart] = field(default_factory=dict)

    def recorded_start(self, env_id: str, seed: int) -> RecordedStart | None:
        return self.starts.get((env_id, int(seed)))


class SimulatorReplay:
    """Replays through this process's simulators from each seed's recorded start: single calls on a one-env
    simulator, `many` in batches of `num_envs` (on the GPU backend; the CPU backend always runs one env).
    `control_mode`: a converted set's mode (None: each task's own); `convert`: the replay takes plans in the tasks'
    own mode (end-effector plans, what operators edit) and converts them step by step, so a rollout's `actions`
    are the converted plan and `source_actions` the given one."""

    def __init__(self, source: ReplaySource, num_envs: int | None = None, control_mode: str | None = None,
                 convert: bool = False):
        self.backend = source.sim_backend
        self.control_mode = control_mode or source.control_mode
        self.convert = convert and self.control_mode is not None
        self.num_envs = 1 if self.convert else batch_size(self.backend, num_envs)
        if self.convert:
            batch_size(self.backend, None)
        self.start_of = source.recorded_start

    def __call__(self, env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        sim = simulator_for(env_id, self.backend, control_mode=self.control_mode)
        start = self.start_of(env_id, seed)
        return sim.replay_converted(seed, actions, start) if self.convert else sim.replay(seed, actions, start)

    def many(self, env_id: str, seeds: list[int], actions: list[np.ndarray]) -> list[Rollout]:
        if self.convert:
            return [self(env_id, seed, a) for seed, a in zip(seeds, actions, strict=True)]
        return self.simulator(env_id).replay_many(seeds, actions, [self.start_of(env_id, s) for s in seeds])

    def simulator(self, env_id: str) -> Simulator:
        """This process's simulator the batched replays of `env_id` run on."""
        return simulator_for(env_id, self.backend, self.num_envs, control_mode=self.control_mode)


def replay_for(source: ReplaySource, *, plans: bool = False, control_mode: str | None = None,
               num_envs: int | None = None) -> SimulatorReplay:
    """The replay of `source`'s episodes: on its physics, in its control mode (or `control_mode`), from its recorded
    starts. `plans`: the replay takes plans in the tasks' own mode (what operators edit) and, where the actions are
    in another mode, converts them as it replays (the operator search; a conversion)."""
    return SimulatorReplay(source, num_envs, control_mode, convert=plans or control_mode is not None)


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
