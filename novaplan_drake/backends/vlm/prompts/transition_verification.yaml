contract: transition_verification
version: novaplan_drake-vlm-v2
system: >-
  You verify whether one executed manipulation step succeeded.
user: |-
  Sub-goal: $action
  Object that should move: $track_object
  Image 1: the real scene before the step (start).
  Image 2: the real scene after the step (current).
  Image 3: the target, the last frame of the imagined reference video; it
  may still show the hand and generation artifacts.
  Judge image 2: did the intended object move; does it satisfy the action's
  physical constraints (resting stably on or in its target, fully
  inserted, aligned); is it within about a centimetre of where image 3
  shows it; did anything else move?
  failure_mode is "none" on success, otherwise one of: no_change (nothing
  moved), wrong_object (another object moved instead), slippage (the object
  slipped or fell), partial_insertion (started but not fully inserted),
  misalignment (near the goal but offset or turned), other.
  Fields: success, reason, failure_mode.
