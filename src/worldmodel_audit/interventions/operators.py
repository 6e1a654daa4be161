"""Intervention operators T_k(a⁺; s0, g, λ): pure edits of a phase-annotated action sequence.

λ is a dict of integers on each parameter's grid; λ = 0 (every parameter zero) is the identity and
`Operator.size(λ)` is the size of the intervention. Displacements are in millimetres of *commanded*
end-effector target offset: pd_ee_delta_pos targets are relative to the current pose, so an open-loop
edit moves the end effector by roughly 40% of what it commands. The build grid and the Hypothesis strategies both
derive from `Operator.params`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED, GRIPPER_OPEN, METRES_PER_ACTION_UNIT, Plan

FAMILIES = (
    "contact",
    "grasp_timing",
    "release_support",
    "goal_transport",
    "push_direction_contact",
    "push_magnitude",
    "post_placement_stability",
)
MM = 0.001

Params = Mapping[str, int]
EditFn = Callable[[np.ndarray, Plan, Params], None]


@dataclass(frozen=True)
class Param:
    """One integer-grid parameter: bounds (inclusive, containing 0), unit of one grid step."""

    name: str
    low: int
    high: int
    unit: str

    def __post_init__(self) -> None:
        if not self.low <= 0 <= self.high or self.low == self.high:
            raise ValueError(f"parameter {self.name}: bounds [{self.low}, {self.high}] must contain 0")

    @property
    def bound(self) -> int:
        return max(-self.low, self.high)


@dataclass(frozen=True)
class Operator:
    """A named intervention with its family, parameter space and build grid (tasks name the operators they use)."""

    name: str
    family: str
    params: tuple[Param, ...]
    build_grid: tuple[Mapping[str, int], ...]
    edit: EditFn
    description: str
    requires_phases: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"operator {self.name}: unknown family {self.family!r}")
        for point in self.build_grid:
            self.validate(point)

    def identity(self) -> dict[str, int]:
        return {p.name: 0 for p in self.params}

    def validate(self, params: Params) -> dict[str, int]:
        """Check λ against the parameter space; returns it as a plain dict of ints."""
        names = {p.name for p in self.params}
        if set(params) != names:
            raise AuditError(f"operator {self.name}: expected parameters {sorted(names)}, got {sorted(params)}")
        out = {}
        for p in self.params:
            value = params[p.name]
            if int(value) != value or not p.low <= value <= p.high:
                raise AuditError(f"operator {self.name}: {p.name}={value} outside [{p.low}, {p.high}] {p.unit}")
            out[p.name] = int(value)
        return out

    def size(self, params: Params) -> float:
        """|λ|: Euclidean norm of the parameters, each normalised by its bound (0 = identity)."""
        return math.sqrt(sum((params[p.name] / p.bound) ** 2 for p in self.params))

    def applies_to(self, plan: Plan) -> bool:
        return all(plan.has(name) for name in self.requires_phases)

    def apply(self, plan: Plan, params: Params, s0: np.ndarray | None = None,
              goal: np.ndarray | None = None) -> np.ndarray:
        """a⁻ = T(a⁺; s0, g, λ): a new, clipped action array; the plan is not modified."""
        params = self.validate(params)
        actions = plan.actions.copy()
        if any(params.values()):
            if not self.applies_to(plan):
                raise AuditError(f"operator {self.name} needs phases {self.requires_phases}")
            self.edit(actions, plan, params)
        return np.clip(actions, -1.0, 1.0).astype(np.float32)


# ---- edit helpers (in place on an [H, 4] pd_ee_delta_pos action array) -------------------------


def spread(actions: np.ndarray, steps: range, displacement_m: np.ndarray) -> None:
    """Add a total end-effector displacement, spread evenly over `steps`."""
    if len(steps):
        actions[steps.start:steps.stop, :3] += np.asarray(displacement_m) / METRES_PER_ACTION_UNIT / len(steps)


def set_gripper(actions: np.ndarray, start: int, count: int, value: float) -> None:
    start = max(start, 0)
    actions[start:min(start + count, len(actions)), 3] = value


def _planar(params: Params, scale: float = MM) -> np.ndarray:
    return np.array([params["dx_mm"] * scale, params["dy_mm"] * scale, 0.0])


def _after(plan: Plan, name: str) -> range:
    """Steps from the start of phase `name` to the end of the plan."""
    return range(plan.phase(name).start, plan.horizon)


def _push_direction(actions: np.ndarray, plan: Plan) -> np.ndarray:
    """Unit xy direction of the push phase (mean commanded motion)."""
    push = actions[plan.phase("push").steps, :2].sum(axis=0)
    return push / max(float(np.linalg.norm(push)), 1e-9)


def _open_lift(actions: np.ndarray, plan: Plan, p: Params) -> None:
    set_gripper(actions, plan.phase("grasp").start, p["open_steps"], GRIPPER_OPEN)


def _early_close(actions: np.ndarray, plan: Plan, p: Params) -> None:
    start = plan.phase("grasp").start
    set_gripper(actions, start - p["lead_steps"], p["lead_steps"], GRIPPER_CLOSED)


def _grasp_offset(actions: np.ndarray, plan: Plan, p: Params) -> None:
    offset = _planar(p)
    spread(actions, plan.phase("approach").steps, offset)
    spread(actions, plan.phase("transport").steps, -offset)


def _goal_shift(actions: np.ndarray, plan: Plan, p: Params) -> None:
    spread(actions, plan.phase("transport").steps, _planar(p))


def _early_release(actions: np.ndarray, plan: Plan, p: Params) -> None:
    n = p["steps_before_end"]
    earliest = plan.phase("lift").start
    start = max(plan.horizon - n, earliest)
    set_gripper(actions, start, plan.horizon - start, GRIPPER_OPEN)


def _late_jitter(actions: np.ndarray, plan: Plan, p: Params) -> None:
    horizon = plan.horizon
    spread(actions, range(horizon - 2, horizon), np.array([p["amp_mm"] * MM, 0.0, 0.0]))


def _no_release(actions: np.ndarray, plan: Plan, p: Params) -> None:
    set_gripper(actions, plan.phase("release").start, p["closed_steps"], GRIPPER_CLOSED)


def _unstable_release(actions: np.ndarray, plan: Plan, p: Params) -> None:
    spread(actions, plan.phase("place").steps, np.array([0.0, 0.0, p["height_mm"] * MM]))


def _post_release_nudge(actions: np.ndarray, plan: Plan, p: Params) -> None:
    spread(actions, plan.phase("release").steps, _planar(p))


def _rotate_push(actions: np.ndarray, plan: Plan, p: Params) -> None:
    theta = math.radians(p["angle_deg"])
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    steps = _after(plan, "push")
    actions[steps.start:, :2] = actions[steps.start:, :2] @ rot.T


def _push_contact_offset(actions: np.ndarray, plan: Plan, p: Params) -> None:
    d = _push_direction(actions, plan)
    normal = np.array([-d[1], d[0], 0.0])
    spread(actions, plan.phase("approach").steps, normal * p["lateral_mm"] * MM)


def _push_height(actions: np.ndarray, plan: Plan, p: Params) -> None:
    spread(actions, plan.phase("lower").steps, np.array([0.0, 0.0, p["raise_mm"] * MM]))


def _scale_push(actions: np.ndarray, plan: Plan, factor: float) -> None:
    steps = _after(plan, "push")
    actions[steps.start:, :3] *= factor


def _push_short(actions: np.ndarray, plan: Plan, p: Params) -> None:
    _scale_push(actions, plan, 1.0 - p["cut_pct"] / 100.0)


def _push_stop(actions: np.ndarray, plan: Plan, p: Params) -> None:
    stop = max(plan.phase("push").stop - p["early_steps"], plan.phase("push").start)
    actions[stop:, :3] = 0.0


def _xy(limit: int) -> tuple[Param, Param]:
    return Param("dx_mm", -limit, limit, "mm"), Param("dy_mm", -limit, limit, "mm")


BUILTIN_OPERATORS: tuple[Operator, ...] = (
    Operator("open-lift", "grasp_timing", (Param("open_steps", 0, 50, "steps"),),
             ({"open_steps": 50},), _open_lift,
             "keep the gripper open for λ steps from the grasp onwards (lift with an open gripper)",
             ("grasp",)),
    Operator("early-close", "grasp_timing", (Param("lead_steps", 0, 20, "steps"),),
             ({"lead_steps": 8},), _early_close,
             "close the gripper λ steps before the grasp, while still descending", ("grasp",)),
    Operator("grasp-offset", "contact", _xy(150), ({"dx_mm": 0, "dy_mm": 80},),
             _grasp_offset, "grasp λ mm off the cube centre (compensated during transport)",
             ("approach", "transport")),
    Operator("goal-shift", "goal_transport", _xy(200), ({"dx_mm": 100, "dy_mm": 0},),
             _goal_shift, "carry the cube λ mm past the goal", ("transport",)),
    Operator("early-release", "release_support", (Param("steps_before_end", 0, 50, "steps"),),
             ({"steps_before_end": 30},), _early_release,
             "open the gripper for the last λ steps (never before the lift): the cube is dropped", ("lift",)),
    Operator("late-jitter", "post_placement_stability", (Param("amp_mm", -100, 100, "mm"),),
             ({"amp_mm": 30},), _late_jitter,
             "move the end effector λ mm during the last two steps: nothing is static at the end"),
    Operator("place-offset", "goal_transport", _xy(200), ({"dx_mm": 100, "dy_mm": 0},),
             _goal_shift, "place cube A λ mm off cube B", ("transport",)),
    Operator("no-release-stack", "release_support", (Param("closed_steps", 0, 50, "steps"),),
             ({"closed_steps": 50},), _no_release,
             "keep the gripper closed for λ steps from the release onwards (carry cube A away)", ("release",)),
    Operator("unstable-release", "release_support", (Param("height_mm", 0, 400, "mm"),),
             ({"height_mm": 300},), _unstable_release,
             "stop lowering λ mm above cube B and let go there (cube A drops)", ("place",)),
    Operator("post-release-nudge", "post_placement_stability", _xy(150),
             ({"dx_mm": 120, "dy_mm": 0},), _post_release_nudge,
             "move the opening gripper λ mm sideways while releasing: cube A is pushed", ("release",)),
    Operator("wrong-direction-push", "push_direction_contact", (Param("angle_deg", -180, 180, "deg"),),
             ({"angle_deg": 180},), _rotate_push,
             "rotate the push (and settle) motion by λ degrees", ("push",)),
    Operator("push-contact-offset", "push_direction_contact", (Param("lateral_mm", -150, 150, "mm"),),
             ({"lateral_mm": 100},), _push_contact_offset,
             "start the push λ mm to the side of the cube's centre line", ("approach", "push")),
    Operator("push-height", "contact", (Param("raise_mm", 0, 250, "mm"),), ({"raise_mm": 120},),
             _push_height, "push λ mm higher than the cube's centre (over its top)", ("lower",)),
    Operator("push-short", "push_magnitude", (Param("cut_pct", 0, 100, "%"),), ({"cut_pct": 70},),
             _push_short, "shorten the push motion by λ percent", ("push",)),
    Operator("push-stop", "push_magnitude", (Param("early_steps", 0, 50, "steps"),),
             ({"early_steps": 20},), _push_stop, "stop the push motion λ steps before it ends", ("push",)),
)
