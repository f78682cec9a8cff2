"""Task dynamics: batched, deterministic, pure numpy (pymunk backends lazily)."""

from coachlab.sims.base import DT, Body, Scene, Task, TaskSpec
from coachlab.sims.registry import make, task_names

__all__ = ["DT", "Body", "Scene", "Task", "TaskSpec", "make", "task_names"]
