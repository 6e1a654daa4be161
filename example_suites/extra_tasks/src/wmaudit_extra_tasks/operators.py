"""Intervention operators for PullCube-v1 and StackPyramid-v1, registered through an entry point.

Each is a pure edit of the expert's phase-annotated plan with an integer-grid parameter space (λ = 0 is the
identity), built from the public helpers in `worldmodel_audit.interventions.operators`.
"""

from __future__ import annotations

import math

import numpy as np

from worldmodel_audit.interventions import MM, Operator, Param, set_gripper, spread
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED, GRIPPER_OPEN, Plan

PULL, PYRAMID = "PullCube-v1", "StackPyramid-v1"


def _direction(actions: np.ndarray, plan: Plan, phase: str) -> np.ndarray:
    motion = actions[plan.phase(phase).steps, :2].sum(axis=0)
    return motion / max(float(np.linalg.norm(motion)), 1e-9)


def _rotate_pull(actions: np.ndarray, plan: Plan, p: dict) -> None:
    theta = math.radians(p["angle_deg"])
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    start = plan.phase("pull").start
    actions[start:, :2] = actions[start:, :2] @ rot.T


def _lift_pull(actions: np.ndarray, plan: Plan, p: dict) -> None:
    spread(actions, plan.phase("lower").steps, np.array([0.0, 0.0, p["raise_mm"] * MM]))


def _short_pull(actions: np.ndarray, plan: Plan, p: dict) -> None:
    start = plan.phase("pull").start
    actions[start:, :3] *= 1.0 - p["cut_pct"] / 100.0


def _offset_pull(actions: np.ndarray, plan: Plan, p: dict) -> None:
    d = _direction(actions, plan, "pull")
    spread(actions, plan.phase("approach").steps, np.array([-d[1], d[0], 0.0]) * p["lateral_mm"] * MM)


def _open_lift_c(actions: np.ndarray, plan: Plan, p: dict) -> None:
    set_gripper(actions, plan.phase("grasp_c").start, p["open_steps"], GRIPPER_OPEN)


def _base_gap(actions: np.ndarray, plan: Plan, p: dict) -> None:
    d = _direction(actions, plan, "transport_a")
    spread(actions, plan.phase("transport_a").steps, np.array([d[0], d[1], 0.0]) * p["gap_mm"] * MM)


def _no_release_a(actions: np.ndarray, plan: Plan, p: dict) -> None:
    set_gripper(actions, plan.phase("release_a").start, p["closed_steps"], GRIPPER_CLOSED)


def _top_offset(actions: np.ndarray, plan: Plan, p: dict) -> None:
    spread(actions, plan.phase("transport_c").steps, np.array([p["dx_mm"] * MM, p["dy_mm"] * MM, 0.0]))


OPERATORS = (
    Operator("pull-direction", "push_direction_contact", (Param("angle_deg", -180, 180, "deg"),),
             ({"angle_deg": 120},), _rotate_pull, "rotate the pull (and settle) motion by λ degrees", ("pull",)),
    Operator("pull-contact-offset", "push_direction_contact", (Param("lateral_mm", -150, 150, "mm"),),
             ({"lateral_mm": 100},), _offset_pull, "start the pull λ mm to the side of the cube", ("approach", "pull")),
    Operator("pull-lift", "contact", (Param("raise_mm", 0, 250, "mm"),), ({"raise_mm": 120},), _lift_pull,
             "stop lowering λ mm early: the gripper passes over the cube", ("lower",)),
    Operator("pull-short", "push_magnitude", (Param("cut_pct", 0, 100, "%"),), ({"cut_pct": 70},),
             _short_pull, "shorten the pull motion by λ percent", ("pull",)),
    Operator("pyramid-open-lift", "grasp_timing", (Param("open_steps", 0, 60, "steps"),),
             ({"open_steps": 60},), _open_lift_c, "keep the gripper open for λ steps from cube C's grasp",
             ("grasp_c",)),
    Operator("pyramid-base-gap", "goal_transport", (Param("gap_mm", -150, 150, "mm"),),
             ({"gap_mm": 100},), _base_gap, "carry cube A λ mm further along its path: A does not touch B",
             ("transport_a",)),
    Operator("pyramid-no-release", "release_support", (Param("closed_steps", 0, 80, "steps"),),
             ({"closed_steps": 80},), _no_release_a, "keep holding cube A for λ steps after placing it",
             ("release_a",)),
    Operator("pyramid-top-offset", "goal_transport", (Param("dx_mm", -200, 200, "mm"),
                                                                  Param("dy_mm", -200, 200, "mm")),
             ({"dx_mm": 0, "dy_mm": 120},), _top_offset, "place cube C λ mm off the middle of A and B",
             ("transport_c",)),
)
