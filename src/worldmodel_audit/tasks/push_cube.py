"""PushCube-v1: push the cube into the goal region on the table."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, move_towards, up
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED

PHASES = ("approach", "lower", "push", "settle")
GOAL_RADIUS = 0.1


@dataclass(frozen=True)
class Stroke:
    """A straight contact stroke that slides an object onto its goal: where the TCP starts, how close it stays,
    at what height and speed it moves, and what its four phases are called."""

    behind: float  # the TCP starts this far behind the object's centre, on the goal line
    contact_gap: float  # and stops this far short of the goal, measured to the object's centre
    height: float
    speed: float  # action units per step while stroking; faster strokes slide past the goal
    hover: float  # approach height above the start
    settle_lift: float = 0.0
    phases: tuple[str, str, str, str] = PHASES


PUSH = Stroke(behind=0.05, contact_gap=0.025, height=0.025, speed=0.25, hover=0.05)


class StrokeExpert:
    """Go behind the object on the goal line, lower the closed gripper, stroke slowly to the goal, settle."""

    def __init__(self, stroke: Stroke = PUSH) -> None:
        self.stroke = stroke
        self.phase = PhaseMachine(stroke.phases)
        self.start: np.ndarray | None = None
        self.end: np.ndarray | None = None

    def _plan_line(self, obj: np.ndarray, goal: np.ndarray) -> None:
        direction = goal - obj
        direction[2] = 0.0
        distance = float(np.linalg.norm(direction))
        direction /= distance
        self.start = obj - direction * self.stroke.behind
        self.end = obj + direction * (distance - self.stroke.contact_gap)
        self.start[2] = self.end[2] = self.stroke.height

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, obj, goal = scene["tcp"], scene["cube"], scene["goal"]
        if self.start is None:
            self._plan_line(obj.copy(), goal.copy())
        start, end, st = self.start, self.end, self.stroke
        step = st.phases.index(self.phase.name)
        if step == 0:
            target = start + up(st.hover)
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(target - tcp) < 0.01)
        elif step == 1:
            action = move_towards(tcp, start, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(start - tcp) < 0.005)
        elif step == 2:
            action = move_towards(tcp, end, GRIPPER_CLOSED, vmax=st.speed)
            self.phase.advance_if(np.linalg.norm((end - tcp)[:2]) < 0.005)
        else:
            action = move_towards(tcp, end + up(st.settle_lift), GRIPPER_CLOSED, gain=0.5)
            self.phase.advance_if(False)
        return action, self.phase.phases[step]


def _in_goal_xy(scene: Scene) -> bool:
    return bool(np.linalg.norm((scene["cube"] - scene["goal"])[:2]) < GOAL_RADIUS)


TASK = Task(
    env_id="PushCube-v1",
    bodies={"tcp": "agent.tcp", "cube": "obj", "goal": "goal_region"},
    goal_body="goal",
    make_expert=StrokeExpert,
    phases=PHASES,
    operators=("wrong-direction-push", "push-contact-offset", "push-height", "push-short", "push-stop"),
    derived_predicates={"is_obj_in_goal_xy": _in_goal_xy},
)
