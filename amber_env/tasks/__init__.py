"""Tasks: reward, termination, success metric and the task part of the observation."""

from .base import Task, TaskResult
from .formation import FormationTask, formation_slots
from .navigation import NavigationTask

TASKS: dict[str, type[Task]] = {FormationTask.name: FormationTask,
                                NavigationTask.name: NavigationTask}

__all__ = ["Task", "TaskResult", "FormationTask", "NavigationTask", "TASKS", "formation_slots",
           "make_task"]


def make_task(cfg) -> Task:
    """Instantiate the task named by ``cfg.task.name``."""
    return TASKS[cfg.task.name](cfg)
