"""What each action dimension means in a task's control mode, or in the modes a set can be converted to."""

from __future__ import annotations

from worldmodel_audit.tasks.base import Task

POSE_DELTA_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz")  # pd_ee_delta_pose: position, then axis-angle rotation
JOINT_PREFIX = {"pd_joint_pos": "q", "pd_joint_delta_pos": "dq"}  # joint targets, or their deltas (normalised)


def action_names(task: Task, control_mode: str | None, width: int) -> tuple[str, ...]:
    """Names of the `width` action dimensions in `control_mode` (None: the task's own), the gripper last."""
    if control_mode in (None, task.control_mode):
        return task.action_names
    if control_mode == "pd_ee_delta_pose":
        return (*POSE_DELTA_NAMES, "gripper")
    prefix = JOINT_PREFIX.get(control_mode, "a")
    return (*(f"{prefix}{i + 1}" for i in range(width - 1)), "gripper")
