contract: recovery_policy
version: novaplan_drake-vlm-v2
system: >-
  You choose how to recover from a failed manipulation step.
user: |-
  Task: $goal
  Failed sub-goal: $action
  Object that should have moved: $track_object
  Actions executed so far:
  $history
  Failure analysis: $failure_mode: $failure_reason
  Recovery actions already tried:
  $previous_recovery_actions
  Image 1: the current real scene, $width x $height pixels.
  Image 2: the target state the failed step aimed for.
  Choose recovery_mode from what you see:
  - retry: nothing changed and the failure looks transient; repeat the
    same sub-goal.
  - grasp: the object dropped, slipped or lies far from the target: grasp
    it again and bring it to the target (a video is generated from image 1
    towards image 2).
  - non_prehensile: the object is nearly at the target, at the right
    height, and one short poke or push with one fingertip fixes it (a
    small offset, a partial insertion).
  - replan: the scene changed so that the plan no longer fits (another
    object moved, the object is gone).
  recovery_action: one imperative sentence, different from those tried.
  mode_justification: discrepancy_summary, why_this_mode.
  annotation and prompt_P: for non_prehensile only, otherwise enabled false
  and the other fields null.
  annotation: enabled, object_name, contact_point_definition (where on the
  object to touch and why: on its side opposite the direction it must
  move), contact_point_2d [x, y]: integer pixel of the contact point in
  image 1 (0 <= x < $width, 0 <= y < $height).
  prompt_P: enabled, title, text (a video prompt: one hand performs exactly
  one poke or push with the chosen fingertip at the contact point, no
  grasp), contact_finger: one of $fingers; name no other finger in the
  text.
  Fields: recovery_mode, recovery_action, mode_justification, annotation,
  prompt_P.
