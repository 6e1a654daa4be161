"""PushCube-v1: push the cube into the goal region on the table."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.plan import GRIPPER_CLOSED
from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, move_towards, up

PHASES = ("approach", "lower", "push", "settle")
BEHIND = 0.05  # start this far behind the cube centre
CONTACT_GAP = 0.025  # TCP stays this far behind the cube centre while pushing
PUSH_HEIGHT = 0.025
PUSH_SPEED = 0.25  # action units per step (0.025 m); faster pushes slide past the goal
GOAL_RADIUS = 0.1


class PushCubeExpert:
    """Go behind the cube on the goal line, lower the closed gripper, push slowly, settle."""

    def __init__(self) -> None:
        self.phase = PhaseMachine(PHASES)
        self.start: np.ndarray | None = None
        self.end: np.ndarray | None = None

    def _plan_line(self, cube: np.ndarray, goal: np.ndarray) -> None:
        direction = goal - cube
        direction[2] = 0.0
        distance = float(np.linalg.norm(direction))
        direction /= distance
        self.start = cube - direction * BEHIND
        self.end = cube + direction * (distance - CONTACT_GAP)
        self.start[2] = self.end[2] = PUSH_HEIGHT

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, cube, goal = scene["tcp"], scene["cube"], scene["goal"]
        if self.start is None:
            self._plan_line(cube.copy(), goal.copy())
        start, end = self.start, self.end
        name = self.phase.name
        if name == "approach":
            target = start + up(0.05)
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(target - tcp) < 0.01)
        elif name == "lower":
            action = move_towards(tcp, start, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(start - tcp) < 0.005)
        elif name == "push":
            action = move_towards(tcp, end, GRIPPER_CLOSED, vmax=PUSH_SPEED)
            self.phase.advance_if(np.linalg.norm((end - tcp)[:2]) < 0.005)
        else:
            action = move_towards(tcp, end, GRIPPER_CLOSED, gain=0.5)
            self.phase.advance_if(False)
        return action, name


def _in_goal_xy(scene: Scene) -> bool:
    return bool(np.linalg.norm((scene["cube"] - scene["goal"])[:2]) < GOAL_RADIUS)


TASK = Task(
    env_id="PushCube-v1",
    bodies={"tcp": "agent.tcp", "cube": "obj", "goal": "goal_region"},
    goal_body="goal",
    make_expert=PushCubeExpert,
    phases=PHASES,
    operators=("wrong-direction-push", "push-contact-offset", "push-height", "push-short", "push-stop"),
    derived_predicates={"is_obj_in_goal_xy": _in_goal_xy},
)
