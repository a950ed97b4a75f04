"""The benchmark tasks: seeded scenes, instructions, ground-truth predicates.

Each task is a scenario (in diagrams/tasks.yaml), an instruction, a seeded
randomisation of the initial scene, a success predicate with partial
progress that reads ground truth (the only code besides the twin video
model that may), and an oracle decomposition for NovaFlow mode.

    stacking         base.py            four-layer block stacking
    sorting          sorting.py         blocks into the matching containers
    search           search.py          hidden object in one of two drawers
    assembly         assembly.py        three peg profiles into a board
    assembly_jammed  assembly.py        the same, first peg starts jammed
    hang_mug, insertion, cup_saucer, open_drawer, water_plant
                     novaflow_tasks.py  NovaFlow's rigid/articulated tasks

base.py says how a runner drives a task (initial scene, observe, progress).
"""

from novaplan_drake.tasks.base import (
    Progress,
    Task,
    TaskError,
    get_task,
    install_observer,
    task_names,
)

__all__ = ["Progress", "Task", "TaskError", "get_task", "install_observer",
           "task_names"]
