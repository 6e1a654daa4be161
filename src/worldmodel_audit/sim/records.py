"""What a simulator hands back: where an episode starts (`ResetState`), the start's camera images (`StartImages`),
the state hash that names a start, and the per-step records of a batch turned into one `Rollout` per env."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from worldmodel_audit.sim import start as starts_
from worldmodel_audit.sim.rollout import Rollout


@dataclass(frozen=True)
class ResetState:
    """Where an episode starts: the first observation, the flat env state, its hash and the goal, and how it relates
    to the recorded start it was asked to reach (`sim.start`: reset, exact, restored or differs; max |Δ| of the
    reset from it)."""

    obs: np.ndarray
    env_state: np.ndarray
    init_state_sha256: str
    goal: np.ndarray
    start: str = starts_.FROM_RESET
    start_delta: float | None = None


@dataclass(frozen=True)
class StartImages:
    """The task's sensor camera images after reset(seed), with the start they show (its state hash and goal)."""

    cameras: tuple[str, ...]
    rgb: np.ndarray  # uint8 [cams, H, W, 3]
    depth: np.ndarray | None  # int16 [cams, H, W, 1] in millimetres (obs_mode rgbd), else None
    init_state_sha256: str
    goal: np.ndarray


def state_hash(env_state: np.ndarray) -> str:
    """sha256 of a flat env state as float32 bytes (with -0.0 folded into 0.0)."""
    flat = np.ascontiguousarray(np.asarray(env_state, dtype=np.float32).ravel() + np.float32(0.0))
    return hashlib.sha256(flat.tobytes()).hexdigest()


class Trace:
    """Per-env step records of one batch, turned into one Rollout per env at the end."""

    def __init__(self, starts: list[ResetState], predicate_names: list[str]):
        self.starts = starts
        self.obs = [[s.obs] for s in starts]
        self.states: list[list[dict[str, np.ndarray]]] = [[] for _ in starts]
        self.flags = {k: [[] for _ in starts] for k in ("success", "terminated", "truncated", *predicate_names)}

    def add_states(self, states: dict[str, np.ndarray]) -> None:
        for i, rows in enumerate(self.states):
            rows.append({k: v[i] for k, v in states.items()})

    def add_flags(self, name: str, values: list[bool]) -> None:
        for row, value in zip(self.flags[name], values, strict=False):
            row.append(value)

    def rollout(self, i: int, seed: int, actions: np.ndarray) -> Rollout:
        states, flag = self.states[i], {k: np.array(v[i], dtype=bool) for k, v in self.flags.items()}
        return Rollout(
            seed=int(seed), actions=actions, obs=np.stack(self.obs[i]),
            env_states={k: np.stack([s[k] for s in states]) for k in states[0]},
            success=flag.pop("success"), terminated=flag.pop("terminated"), truncated=flag.pop("truncated"),
            predicates=flag, init_state_sha256=self.starts[i].init_state_sha256, goal=self.starts[i].goal,
            start=self.starts[i].start, start_delta=self.starts[i].start_delta,
        )
