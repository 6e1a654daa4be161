"""PullCube-v1: pull the cube back (toward the robot) into the goal region, with the closed gripper behind it."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.plan import GRIPPER_CLOSED
from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, move_towards, up

PHASES = ("approach", "lower", "pull", "settle")
BEHIND = 0.045  # TCP starts this far beyond the cube centre, on the side away from the goal
CONTACT_GAP = 0.03  # and stays this far from the cube centre while pulling
HEIGHT = 0.02
SPEED = 0.25  # action units per step while pulling
GOAL_RADIUS = 0.1


class PullCubeExpert:
    """Hover over the far side of the cube, lower the closed gripper behind it, pull it onto the goal, settle."""

    def __init__(self) -> None:
        self.phase = PhaseMachine(PHASES)
        self.start: np.ndarray | None = None
        self.end: np.ndarray | None = None

    def _plan(self, cube: np.ndarray, goal: np.ndarray) -> None:
        direction = goal - cube
        direction[2] = 0.0
        distance = float(np.linalg.norm(direction))
        direction /= distance
        self.start = cube - direction * BEHIND
        self.end = cube + direction * (distance - CONTACT_GAP)
        self.start[2] = self.end[2] = HEIGHT

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, cube, goal = scene["tcp"], scene["cube"], scene["goal"]
        if self.start is None:
            self._plan(cube.copy(), goal.copy())
        name = self.phase.name
        if name == "approach":
            target = self.start + up(0.08)
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(target - tcp) < 0.01)
        elif name == "lower":
            action = move_towards(tcp, self.start, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(self.start - tcp) < 0.005)
        elif name == "pull":
            action = move_towards(tcp, self.end, GRIPPER_CLOSED, vmax=SPEED)
            self.phase.advance_if(np.linalg.norm((self.end - tcp)[:2]) < 0.005)
        else:
            action = move_towards(tcp, self.end + up(0.05), GRIPPER_CLOSED, gain=0.5)
            self.phase.advance_if(False)
        return action, name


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
