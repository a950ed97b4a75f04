contract: rollout_score
version: novaplan_drake-vlm-v2
system: >-
  You estimate how promising an imagined plan is.
user: |-
  Task: $goal
  Plan imagined from image 1:
  $actions
  Image 1 is the current real scene; image 2 is the final frame imagined
  after the plan. Give confidence (0 to 1) that the state of image 2 is on
  the way to completing the task (objects in their final places count;
  an order broken or an object knocked over counts against it), and
  steps_to_goal: how many actions are still needed after image 2 (0 if the
  task is complete there).
  Fields: confidence, steps_to_goal.
