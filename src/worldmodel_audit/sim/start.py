"""Recorded starts: the env state a set recorded after reset(seed), and how a replay on any machine reaches it.

`reset(seed)` is bitwise reproducible on one machine but not across CPU families: on an AMD EPYC (AVX2) it put
6 of the shipped set's 21 test starts 1 ulp away from the ones recorded on the build machine. A replay therefore
resets, compares the state it got with the recorded start, and, where they differ by at most `START_ATOL`, sets
the differing entities to the recorded values, so that every replay begins at the very start the label was
recorded from (its state hash included). Beyond the tolerance the start is someone else's: it is not restored,
and the replay's state hash says so.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import FRAGILITY_ULPS, START_ATOL
from worldmodel_audit.core.errors import AuditError

# How a replay's start relates to the recorded start it was asked to reach (`Rollout.start`).
FROM_RESET = "reset"  # no recorded start was given: the start is whatever reset(seed) gives here
EXACT = "exact"  # reset(seed) landed on the recorded start bitwise
RESTORED = "restored"  # reset(seed) landed within START_ATOL; the recorded values were set
DIFFERS = "differs"  # beyond START_ATOL (or another set of bodies): an edit or another env, never restored
START_KINDS = (FROM_RESET, EXACT, RESTORED, DIFFERS)


@dataclass(frozen=True)
class RecordedStart:
    """The state after reset(seed) as a set recorded it: each state-dict entry ("actors/cube" -> float32 [13]),
    with the hash of the flat state and the goal."""

    seed: int
    state: Mapping[str, np.ndarray]
    init_state_sha256: str
    goal: np.ndarray

    def to_json(self) -> dict[str, list[float]]:
        """The state entries as lists of floats (float32 values round-trip exactly through JSON)."""
        return {k: [float(x) for x in np.asarray(v, np.float32).ravel()] for k, v in self.state.items()}

    @classmethod
    def from_json(cls, seed: int, state: Mapping[str, Any], init_state_sha256: str, goal: Any) -> RecordedStart:
        try:
            entries = {str(k): np.asarray(v, np.float32).reshape(-1) for k, v in state.items()}
        except (TypeError, ValueError, AttributeError) as exc:
            raise AuditError(f"a recorded start state must map entry names to lists of numbers ({exc})") from exc
        return cls(int(seed), entries, str(init_state_sha256), np.asarray(goal, np.float32))


# (env_id, seed) -> the recorded start a replay of that seed must reach, or None (replay from reset(seed) as is)
StartBook = Callable[[str, int], "RecordedStart | None"]


def state_delta(current: Mapping[str, np.ndarray], recorded: Mapping[str, np.ndarray]) -> float:
    """max |current − recorded| over every entry; inf when the entries or their shapes differ."""
    if set(current) != set(recorded):
        return math.inf
    worst = 0.0
    for key, value in recorded.items():
        now = np.asarray(current[key], np.float32).reshape(-1)
        want = np.asarray(value, np.float32).reshape(-1)
        if now.shape != want.shape:
            return math.inf
        if not np.array_equal(now, want):
            diff = float(np.max(np.abs(now.astype(np.float64) - want.astype(np.float64))))
            worst = max(worst, diff if math.isfinite(diff) else math.inf)
    return worst


def start_kind(delta: float, atol: float = START_ATOL) -> str:
    """What a replay does with a recorded start that reset(seed) missed by `delta`."""
    return EXACT if delta == 0.0 else RESTORED if delta <= atol else DIFFERS


def ulp_shift(values: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """float32 `values`, each moved by its integer number of ulps in `steps` (negative: down)."""
    out = np.asarray(values, np.float32).copy()
    steps = np.asarray(steps, np.int64)
    for direction in (1, -1):
        left = np.where(np.sign(steps) == direction, np.abs(steps), 0)
        toward = np.float32(np.inf if direction > 0 else -np.inf)
        while left.any():
            out = np.where(left > 0, np.nextafter(out, toward), out).astype(np.float32)
            left = np.maximum(left - 1, 0)
    return out


def perturbed(start: RecordedStart, entries: Mapping[str, slice], rng: np.random.Generator,
              ulps: int = FRAGILITY_ULPS) -> RecordedStart:
    """The start with each value in `entries` (positions, orientations, joint positions) moved by a random number
    of ulps in [-ulps, ulps]: a start another machine's reset(seed) could have given."""
    state = {k: np.asarray(v, np.float32).copy() for k, v in start.state.items()}
    for key, part in entries.items():
        piece = state[key][part]
        state[key][part] = ulp_shift(piece, rng.integers(-ulps, ulps + 1, piece.shape))
    return RecordedStart(start.seed, state, "", start.goal)
