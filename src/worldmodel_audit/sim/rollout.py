"""A simulator rollout as plain arrays: what replay returns and what the audit set stores."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from worldmodel_audit.sim.start import DIFFERS, FROM_RESET, RecordedStart


@dataclass(frozen=True)
class Rollout:
    """Replay of `actions` from reset(seed): per-step observations, env states, success and predicates."""

    seed: int
    actions: np.ndarray  # [T, A] float32
    obs: np.ndarray  # [T+1, D] float32; obs[0] is the observation after reset(seed)
    env_states: dict[str, np.ndarray]  # "actors/cube" -> [T+1, 13] float32 (ManiSkill state-dict layout)
    success: np.ndarray  # [T] bool
    terminated: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [T] bool, as env.step returns
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # [T] bool
    predicates: dict[str, np.ndarray] = field(default_factory=dict)  # name -> [T] bool
    init_state_sha256: str = ""
    goal: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    source_actions: np.ndarray | None = None  # [T, A'] the task-mode plan these actions were converted from
    start: str = FROM_RESET  # how the start relates to the recorded one the replay was given (`sim.start`)
    start_delta: float | None = None  # max |reset(seed) − recorded start| (None: no recorded start was given)

    @property
    def succeeded(self) -> bool:
        """The branch label: success at the final step of the horizon."""
        return bool(self.success[-1]) if len(self.success) else False

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    def first_state(self) -> RecordedStart:
        """The start this rollout began from, as a set records it (its first env-state row, hash and goal)."""
        return RecordedStart(self.seed, {k: v[0] for k, v in self.env_states.items()}, self.init_state_sha256,
                             self.goal)


def final_predicates(predicates: Mapping[str, np.ndarray]) -> dict[str, bool]:
    """Each predicate's value at the last step (the verdict's inputs), skipping any never recorded."""
    return {k: bool(v[-1]) for k, v in predicates.items() if len(v)}


def start_matches(rollout: Rollout, init_state_sha256: str, goal: np.ndarray) -> tuple[bool, bool]:
    """(same initial state, same goal) of a replay against a recorded start: the one same-start predicate.

    Both are exact: the state hash is of float32 bytes and goals round-trip exactly through float32 and JSON. On
    another machine they hold because the replay reached the recorded start (`sim.start`), not by chance.
    """
    same_goal = rollout.goal.shape == np.shape(goal) and bool(np.array_equal(rollout.goal, np.asarray(goal,
                                                                                                      np.float32)))
    return rollout.init_state_sha256 == init_state_sha256, same_goal


def same_start(rollout: Rollout, init_state_sha256: str, goal: np.ndarray) -> bool:
    """The replay started where the recorded branch did (B_reset and B_goal both hold) and reached the recorded
    start it was given, if any (a start state that disagrees with its own hash is no recorded start)."""
    return all(start_matches(rollout, init_state_sha256, goal)) and rollout.start != DIFFERS
