"""StackCube-v1: place cube A on cube B and let go."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, grasp_from_above, move_towards, up
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED, GRIPPER_OPEN

PHASES = ("approach", "descend", "grasp", "lift", "transport", "place", "release", "retreat")
HOVER = 0.06
CUBE_SIZE = 0.04  # edge length; cube A's centre rests this far above cube B's


class StackCubeExpert:
    """Grasp cube A, lift, carry above cube B, lower onto it, open and retreat upwards."""

    def __init__(self) -> None:
        self.phase = PhaseMachine(PHASES)

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, cube_a, cube_b = scene["tcp"], scene["cubeA"], scene["cubeB"]
        place = cube_b + up(CUBE_SIZE)
        name = self.phase.name
        action = grasp_from_above(self.phase, tcp, cube_a, HOVER)
        if action is None:
            action = self._after_grasp(name, tcp, place, cube_b)
        return action, name

    def _after_grasp(self, name: str, tcp: np.ndarray, place: np.ndarray, cube_b: np.ndarray) -> np.ndarray:
        if name == "lift":
            target = np.array([tcp[0], tcp[1], cube_b[2] + 0.10])
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            self.phase.advance_if(tcp[2] > cube_b[2] + 0.07)
        elif name == "transport":
            target = place + up(CUBE_SIZE)
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm((target - tcp)[:2]) < 0.005)
        elif name == "place":
            action = move_towards(tcp, place, GRIPPER_CLOSED)
            self.phase.advance_if(np.linalg.norm(place - tcp) < 0.004)
        elif name == "release":
            action = move_towards(tcp, place, GRIPPER_OPEN)
            self.phase.advance_if(True, min_steps=3)
        else:
            action = move_towards(tcp, place + up(HOVER), GRIPPER_OPEN)
            self.phase.advance_if(False)
        return action


TASK = Task(
    env_id="StackCube-v1",
    bodies={"tcp": "agent.tcp", "cubeA": "cubeA", "cubeB": "cubeB"},
    goal_body="cubeB",
    make_expert=StackCubeExpert,
    phases=PHASES,
    operators=("open-lift", "grasp-offset", "place-offset", "no-release-stack", "unstable-release",
               "post-release-nudge"),
    predicates=("is_cubeA_grasped", "is_cubeA_on_cubeB", "is_cubeA_static"),
)
