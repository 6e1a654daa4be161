"""Task lookup: the built-in tasks plus any registered through the `worldmodel_audit.tasks` entry points."""

from __future__ import annotations

from functools import cache

from worldmodel_audit.core.entrypoints import load_plugins, lookup
from worldmodel_audit.tasks import pick_cube, push_cube, stack_cube
from worldmodel_audit.tasks.base import Task

BUILTIN_TASKS: tuple[Task, ...] = (pick_cube.TASK, stack_cube.TASK, push_cube.TASK)
ENTRY_POINT_GROUP = "worldmodel_audit.tasks"


@cache
def all_tasks() -> dict[str, Task]:
    """Every known task by env id: built-ins first, then entry-point tasks."""
    return load_plugins(ENTRY_POINT_GROUP, Task, lambda task: task.env_id, BUILTIN_TASKS)


def get_task(env_id: str) -> Task:
    """The task for a ManiSkill env id, or a clear error listing the known ones."""
    return lookup(all_tasks(), env_id, "task")
