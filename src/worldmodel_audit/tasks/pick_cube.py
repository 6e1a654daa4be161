"""PickCube-v1: grasp the cube and hold it still at the goal position."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, grasp_from_above, move_towards, up
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED

PHASES = ("approach", "descend", "grasp", "lift", "transport", "hold")
HOVER = 0.06  # metres above the cube before descending
LIFT = 0.05


class PickCubeExpert:
    """Approach above the cube, descend, close, lift, carry to the goal and hold still."""

    def __init__(self) -> None:
        self.phase = PhaseMachine(PHASES)
        self.lift_target: np.ndarray | None = None

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, cube, goal = scene["tcp"], scene["cube"], scene["goal"]
        name = self.phase.name
        action = grasp_from_above(self.phase, tcp, cube, HOVER)
        if action is None:
            action = self._after_grasp(name, tcp, goal)
        return action, name

    def _after_grasp(self, name: str, tcp: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if name == "lift":
            if self.lift_target is None:
                self.lift_target = tcp + up(LIFT)
            action = move_towards(tcp, self.lift_target, GRIPPER_CLOSED)
            self.phase.advance_if(tcp[2] > self.lift_target[2] - 0.01 or tcp[2] > goal[2])
        elif name == "transport":
            action = move_towards(tcp, goal, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(goal - tcp) < 0.01)
        else:
            action = move_towards(tcp, goal, GRIPPER_CLOSED, gain=0.5)
            self.phase.advance_if(False)
        return action


TASK = Task(
    env_id="PickCube-v1",
    bodies={"tcp": "agent.tcp", "cube": "cube", "goal": "goal_site"},
    goal_body="goal",
    make_expert=PickCubeExpert,
    phases=PHASES,
    operators=("open-lift", "early-close", "grasp-offset", "goal-shift", "early-release", "late-jitter"),
    predicates=("is_obj_placed", "is_robot_static", "is_grasped"),
)
