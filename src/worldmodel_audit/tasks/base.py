"""What a task supplies: env id, control mode, horizon, scene bodies, goal, predicates, expert, operators."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from worldmodel_audit.tasks.plan import GRIPPER_CLOSED, GRIPPER_OPEN, METRES_PER_ACTION_UNIT

# Positions (metres, world frame) of the task's named bodies at one step.
Scene = Mapping[str, np.ndarray]


class Expert(Protocol):
    """A closed-loop scripted policy over privileged scene positions; one instance per episode."""

    def act(self, scene: Scene) -> tuple[np.ndarray, str]:
        """Return the next action and the name of the phase it belongs to."""
        ...


@dataclass(frozen=True)
class Task:
    """A ManiSkill task the audit knows how to solve and intervene on."""

    env_id: str
    bodies: Mapping[str, str]  # scene key -> attribute path on the unwrapped env ("agent.tcp", "cube")
    goal_body: str  # scene key whose initial position is the goal g
    make_expert: Callable[[], Expert]
    phases: tuple[str, ...]
    operators: tuple[str, ...]  # names of the operators that apply
    predicates: tuple[str, ...] = ()  # boolean keys of the env's `info`, recorded per step
    derived_predicates: Mapping[str, Callable[[Scene], bool]] | None = None
    control_mode: str = "pd_ee_delta_pos"
    horizon: int = 50
    action_dim: int = 4
    action_names: tuple[str, ...] = ("dx", "dy", "dz", "gripper")  # pd_ee_delta_pos
    # the camera `wmaudit render` and the report's filmstrips use: (eye, target) in metres, closer than
    # ManiSkill's default human-render view (None), so 4 cm cubes stay visible at 128 px
    render_camera: tuple[tuple[float, float, float], tuple[float, float, float]] | None = (
        (0.45, 0.5, 0.4), (0.0, 0.0, 0.1))

    def goal(self, scene: Scene) -> np.ndarray:
        """The goal g as stored in the audit set (float32 position)."""
        return np.asarray(scene[self.goal_body], dtype=np.float32)

    def null_actions(self) -> np.ndarray:
        """Hold still with the gripper open: a base this already solves needs no manipulation."""
        actions = np.zeros((self.horizon, self.action_dim), dtype=np.float32)
        actions[:, -1] = GRIPPER_OPEN
        return actions


def move_towards(tcp: np.ndarray, target: np.ndarray, grip: float, gain: float = 1.0,
                 vmax: float = 1.0) -> np.ndarray:
    """A pd_ee_delta_pos action moving the TCP towards `target` with proportional gain."""
    delta = np.clip(gain * (target - tcp) / METRES_PER_ACTION_UNIT, -vmax, vmax)
    return np.array([*delta, grip], dtype=np.float32)


def up(height: float) -> np.ndarray:
    """A vertical offset of `height` metres."""
    return np.array([0.0, 0.0, height])


class PhaseMachine:
    """Bookkeeping for phase-scripted experts: current phase index and steps spent in it."""

    def __init__(self, phases: tuple[str, ...]):
        self.phases = phases
        self.index = 0
        self.steps_in_phase = 0

    @property
    def name(self) -> str:
        return self.phases[self.index]

    def advance_if(self, done: bool, min_steps: int = 0) -> None:
        """Count a step in the current phase and move on when `done` (after at least `min_steps`)."""
        self.steps_in_phase += 1
        if done and self.steps_in_phase >= min_steps and self.index < len(self.phases) - 1:
            self.index += 1
            self.steps_in_phase = 0


def grasp_from_above(phase: PhaseMachine, tcp: np.ndarray, obj: np.ndarray, hover: float) -> np.ndarray | None:
    """The approach / descend / grasp phases shared by pick-and-place experts; None once past them."""
    name = phase.name
    if name == "approach":
        target = obj + up(hover)
        action = move_towards(tcp, target, GRIPPER_OPEN)
        phase.advance_if(np.linalg.norm(target - tcp) < 0.01)
    elif name == "descend":
        action = move_towards(tcp, obj, GRIPPER_OPEN)
        phase.advance_if(np.linalg.norm(obj - tcp) < 0.005)
    elif name == "grasp":
        action = move_towards(tcp, obj, GRIPPER_CLOSED)
        phase.advance_if(True, min_steps=4)
    else:
        return None
    return action
