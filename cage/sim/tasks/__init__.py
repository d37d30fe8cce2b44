"""The benchmark's tasks, one module each; `TASKS` names them in a fixed order."""

from __future__ import annotations

from cage.sim.tasks.base import Task, TaskSpec, sample_init
from cage.sim.tasks.dumping import Dumping
from cage.sim.tasks.transport import Transport

TASK_CLASSES: dict[str, type[Task]] = {"transport": Transport, "dumping": Dumping}
TASKS: tuple[str, ...] = tuple(TASK_CLASSES)


def task_class(name: str) -> type[Task]:
    """The Task subclass of task ``name``."""
    if name not in TASK_CLASSES:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASK_CLASSES[name]


def task_spec(name: str) -> TaskSpec:
    """The spec of task ``name`` (stages, randomized objects and their regions, episode length)."""
    return task_class(name).spec


__all__ = ["TASKS", "Task", "TaskSpec", "sample_init", "task_class", "task_spec"]
