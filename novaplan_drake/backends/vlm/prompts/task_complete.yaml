contract: task_complete
version: novaplan_drake-vlm-v2
system: >-
  You decide whether a manipulation task is complete.
user: |-
  Task: $goal
  Actions executed so far:
  $history
  Image 1 is the current scene. Is every part of the task done, with each
  object resting stably where the task wants it?
  Fields: task_complete, reason.
