"""Tasks: experts, goals and predicates per ManiSkill environment."""

from worldmodel_audit.tasks.base import Expert, Scene, Task
from worldmodel_audit.tasks.registry import all_tasks, get_task

__all__ = ["Expert", "Scene", "Task", "all_tasks", "get_task"]
