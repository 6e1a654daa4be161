"""PullCube-v1: pull the cube back (toward the robot) into the goal region, with the closed gripper behind it."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.tasks.base import Scene, Task
from worldmodel_audit.tasks.push_cube import Stroke, StrokeExpert

PHASES = ("approach", "lower", "pull", "settle")
GOAL_RADIUS = 0.1
# The goal lies toward the robot, so the closed gripper goes in beyond the cube and drags it back.
PULL = Stroke(behind=0.045, contact_gap=0.03, height=0.02, speed=0.25, hover=0.08, settle_lift=0.05, phases=PHASES)


class PullCubeExpert(StrokeExpert):
    """Hover over the far side of the cube, lower the closed gripper behind it, pull it onto the goal, settle."""

    def __init__(self) -> None:
        super().__init__(PULL)


def _in_goal_xy(scene: Scene) -> bool:
    return bool(np.linalg.norm((scene["cube"] - scene["goal"])[:2]) < GOAL_RADIUS)


def _behind_cube(scene: Scene) -> bool:
    """The TCP is on the far side of the cube from the goal, low enough to drag it."""
    to_goal = (scene["goal"] - scene["cube"])[:2]
    to_tcp = (scene["tcp"] - scene["cube"])[:2]
    return bool(np.dot(to_goal, to_tcp) < 0 and scene["tcp"][2] < 0.05)


TASK = Task(
    env_id="PullCube-v1",
    bodies={"tcp": "agent.tcp", "cube": "obj", "goal": "goal_region"},
    goal_body="goal",
    make_expert=PullCubeExpert,
    phases=PHASES,
    operators=("pull-direction", "pull-lift", "pull-short", "pull-contact-offset"),
    derived_predicates={"is_obj_in_goal_xy": _in_goal_xy, "is_tcp_behind_cube": _behind_cube},
)
