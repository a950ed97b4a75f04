contract: task_structure
version: novaplan_drake-vlm-v2
system: >-
  You analyse the structure of a manipulation task before any planning.
user: |-
  Task: $goal
  Actions executed so far:
  $history
  Image 1 is the current scene. Look first at what is already done: an
  object that already sits where the task wants it is a completed subtask
  and stays where it is. Decompose what remains into subtasks and list
  ordering_dependencies: sentences of the form "A before B" for orders that
  physics imposes (a tower is built from the bottom up, an object resting
  on another must be moved before the one below it, a part that sits under
  another goes in first). Sharing a container or the table is not a
  dependency.
  - is_coupled: true when the remaining subtasks must happen in an order.
  - plan_in_advance_allowed: false when the outcome depends on something
    not yet visible (a hidden object, closed drawers, a search): then the
    robot must act, look and decide again.
  - horizon: how many actions remain to plan ahead; 0 if the task is
    already complete.
  Fields: visual_analysis {relevant_objects_detected, completed_subtasks,
  pending_subtasks}, subtasks [{index, description, target_object}],
  ordering_dependencies, is_coupled, plan_in_advance_allowed, horizon,
  coupling_reason, reasoning.
