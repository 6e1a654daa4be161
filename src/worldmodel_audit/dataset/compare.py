"""A replay against the branch it re-creates: what must agree on every machine (start, goal, obs0, label) and how far
the trajectory drifted (max |Δ| per observation slice), which is a property of one machine's floating point.

Contact is chaotic: replaying the shipped set on another CPU family, with every start reached exactly, gave 1109 of
1109 equal labels, 543 bitwise-equal trajectories and 1073 within `TRAJECTORY_ATOL` (a tumbling cube's pose moved
up to 0.1 m in the other 36). So a trajectory beyond the tolerance is reported, never a failed check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from worldmodel_audit.core.defaults import START_ATOL, TRAJECTORY_ATOL
from worldmodel_audit.dataset.format import Branch
from worldmodel_audit.sim import start as starts_
from worldmodel_audit.sim.rollout import Rollout

Layout = Sequence[tuple[str, int, int]]  # (observation slice name, start, stop), as Simulator.observation_layout


def is_velocity(name: str) -> bool:
    """Velocity slices (`agent/qvel`, ...) jump at every contact; the trajectory tolerance leaves them out."""
    return name.rsplit("/", 1)[-1].endswith("vel")


def max_abs(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| as a float; inf for different shapes or non-finite differences, 0 for empty arrays."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return math.inf
    if a.size == 0:
        return 0.0
    diff = np.abs(a - b)
    return float(diff.max()) if np.all(np.isfinite(diff)) else math.inf


def slice_deltas(stored: np.ndarray, replayed: np.ndarray, layout: Layout) -> dict[str, float]:
    """max |Δ| over the whole trajectory per observation slice (the whole vector when there is no layout)."""
    if stored.shape != replayed.shape:
        return {name: math.inf for name, _, _ in layout} or {"obs": math.inf}
    if not layout:
        return {"obs": max_abs(stored, replayed)}
    return {name: max_abs(stored[:, lo:hi], replayed[:, lo:hi]) for name, lo, hi in layout}


def trajectory_delta(slices: Mapping[str, float]) -> float:
    """max |Δ| over the non-velocity slices of `slice_deltas`: what `TRAJECTORY_ATOL` bounds."""
    return max((v for k, v in slices.items() if not is_velocity(k)), default=0.0)


@dataclass(frozen=True)
class Agreement:
    """One replayed branch against its stored self."""

    label: bool  # the replay ends as the stored label says
    start: str  # how the replay reached the recorded start (`sim.start`: exact, restored, differs, reset)
    start_delta: float | None  # max |reset(seed) − recorded start|
    same_start: bool  # the replay began at the stored state hash
    obs0_delta: float  # max |replayed obs0 − stored obs0|
    goal_delta: float  # max |env goal − stored goal|
    bitwise: bool  # the replay's arrays hash as the stored ones
    slices: dict[str, float] = field(default_factory=dict)  # max |Δobs| per slice over the trajectory

    @property
    def trajectory_delta(self) -> float:
        """max |Δ| over the non-velocity slices: what `within_tolerance` compares."""
        return trajectory_delta(self.slices)

    @property
    def within_tolerance(self) -> bool:
        return self.trajectory_delta <= TRAJECTORY_ATOL

    def problems(self) -> list[str]:
        """What disagrees that must agree on every machine (empty: the branch holds)."""
        out = []
        if self.start == starts_.DIFFERS:
            out.append(f"start: reset(seed) is {self.start_delta:.3g} from the recorded start (tolerance "
                       f"{START_ATOL:g}): the recorded start was edited, or made by another env")
        elif not self.same_start:
            out.append("start: the replay did not begin at the recorded state hash")
        if not self.obs0_delta <= START_ATOL:
            out.append(f"obs0: {self.obs0_delta:.3g} from the observation of the recorded start")
        if not self.goal_delta <= START_ATOL:
            out.append(f"goal: {self.goal_delta:.3g} from the env's goal at the recorded start")
        if not self.label:
            out.append("label: the replay's final success differs from the stored label")
        return out


def agreement(branch: Branch, rollout: Rollout, digest: str, layout: Layout) -> Agreement:
    """Compare a replay of `branch` (and `digest`, the hash of its arrays as the set would store them) with the
    stored branch."""
    obs, stored = np.asarray(rollout.obs, np.float32), np.asarray(branch.obs, np.float32)
    return Agreement(
        label=rollout.succeeded == branch.success, start=rollout.start, start_delta=rollout.start_delta,
        same_start=rollout.init_state_sha256 == branch.init_state_sha256,
        obs0_delta=max_abs(stored[:1], obs[:1]) if len(stored) and len(obs) else math.inf,
        goal_delta=max_abs(branch.goal, rollout.goal), bitwise=digest == branch.data_sha256,
        slices=slice_deltas(stored, obs, layout))


def worst(rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """The largest value of each key over `rows`."""
    out: dict[str, float] = {}
    for row in rows:
        for k, v in row.items():
            out[k] = max(out.get(k, 0.0), v)
    return out
