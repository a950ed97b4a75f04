"""The benchmark tasks: seeded scenes, instructions, ground-truth predicates.

Each task is a scenario (in diagrams/tasks.yaml), an instruction, a seeded
randomisation of the initial scene, a success predicate with partial
progress that reads ground truth (the only code besides the twin video
model that may), and an oracle decomposition for NovaFlow mode.
"""

from novaplan_drake.tasks.base import (
    Progress,
    Task,
    TaskError,
    get_task,
    task_names,
)

__all__ = ["Progress", "Task", "TaskError", "get_task", "task_names"]
