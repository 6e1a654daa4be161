"""StackPyramid-v1: put cube A next to cube B, then cube C on top of both."""

from __future__ import annotations

import numpy as np

from worldmodel_audit.tasks.base import PhaseMachine, Scene, Task, move_towards, up
from worldmodel_audit.tasks.plan import GRIPPER_CLOSED, GRIPPER_OPEN

CYCLE = ("approach", "descend", "grasp", "lift", "transport", "place", "release", "raise")
PHASES = (*(f"{p}_a" for p in CYCLE), *(f"{p}_c" for p in CYCLE[:-1]), "retreat")
CUBE = 0.04  # edge length
BESIDE = 0.054  # cube A's centre ends this far from B's: clear of B at any yaw, within the 0.0616 m "next to"
HOVER = 0.06
CARRY_Z = {"a": 0.10, "c": 0.13}
PLACE_STEPS = 12  # give up waiting for the cube to settle after this many steps
RELEASE_RISE = 0.015  # rise while opening, so a finger never sweeps the neighbouring cube
DROP = 0.006  # cube C is let go this far above resting on A and B, so it does not wedge them apart


class StackPyramidExpert:
    """Two pick-and-place cycles: A beside B (on A's side of B), then C onto the middle of A and B."""

    def __init__(self) -> None:
        self.phase = PhaseMachine(PHASES)
        self.beside: np.ndarray | None = None

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        tcp, a, b, c = scene["tcp"], scene["cubeA"], scene["cubeB"], scene["cubeC"]
        if self.beside is None:
            # Along y, on A's side of B: the fingers close along x, so neither finger ever sits between A and B.
            side = 1.0 if a[1] >= b[1] else -1.0
            self.beside = np.array([b[0], b[1] + side * BESIDE, b[2]])

        name = self.phase.name
        if name == "retreat":
            action = move_towards(tcp, np.array([tcp[0], tcp[1], 0.15]), GRIPPER_OPEN)
            self.phase.advance_if(False)
            return action, name
        step, cube = name.rsplit("_", 1)
        obj = a if cube == "a" else c
        place = self.beside if cube == "a" else (a + b) / 2 + up(CUBE + DROP)
        return self._cycle(step, cube, tcp, obj, place), name

    def _cycle(self, step: str, cube: str, tcp: np.ndarray, obj: np.ndarray, place: np.ndarray) -> np.ndarray:
        advance = self.phase.advance_if
        if step == "approach":
            target = obj + up(HOVER)
            action = move_towards(tcp, target, GRIPPER_OPEN)
            advance(np.linalg.norm(target - tcp) < 0.01)
        elif step == "descend":
            action = move_towards(tcp, obj, GRIPPER_OPEN)
            advance(np.linalg.norm(obj - tcp) < 0.005)
        elif step == "grasp":
            action = move_towards(tcp, obj, GRIPPER_CLOSED)
            advance(True, min_steps=4)
        elif step == "lift":
            action = move_towards(tcp, np.array([tcp[0], tcp[1], CARRY_Z[cube]]), GRIPPER_CLOSED)
            advance(tcp[2] > CARRY_Z[cube] - 0.02)
        elif step == "transport":
            target = np.array([place[0], place[1], CARRY_Z[cube]])
            action = move_towards(tcp, target, GRIPPER_CLOSED)
            advance(np.linalg.norm((target - tcp)[:2]) < 0.005)
        elif step == "place":
            action = move_towards(tcp, place, GRIPPER_CLOSED, gain=0.7)
            settled = np.linalg.norm((place - tcp)[:2]) < 0.004 and tcp[2] < place[2] + 0.006
            advance(settled or self.phase.steps_in_phase >= PLACE_STEPS)
        elif step == "release":
            action = move_towards(tcp, place + up(RELEASE_RISE), GRIPPER_OPEN)
            advance(True, min_steps=3)
        else:  # raise
            action = move_towards(tcp, place + up(HOVER), GRIPPER_OPEN)
            advance(tcp[2] > place[2] + HOVER - 0.02)
        return action


def _near(p: np.ndarray, q: np.ndarray) -> bool:
    return bool(np.linalg.norm((p - q)[:2]) <= np.linalg.norm([CUBE, CUBE]) + 0.005)


def _a_beside_b(scene: Scene) -> bool:
    return _near(scene["cubeA"], scene["cubeB"]) and abs(scene["cubeA"][2] - scene["cubeB"][2]) < 0.01


def _c_on_top(scene: Scene) -> bool:
    c = scene["cubeC"]
    return all(_near(c, scene[k]) and c[2] - scene[k][2] > 0.02 for k in ("cubeA", "cubeB"))


TASK = Task(
    env_id="StackPyramid-v1",
    bodies={"tcp": "agent.tcp", "cubeA": "cubeA", "cubeB": "cubeB", "cubeC": "cubeC"},
    goal_body="cubeB",
    make_expert=StackPyramidExpert,
    phases=PHASES,
    operators=("pyramid-open-lift", "pyramid-base-gap", "pyramid-no-release", "pyramid-top-offset"),
    derived_predicates={"is_cubeA_beside_cubeB": _a_beside_b, "is_cubeC_on_top": _c_on_top},
    horizon=130,
)
