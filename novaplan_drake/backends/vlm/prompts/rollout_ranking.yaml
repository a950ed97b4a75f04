contract: rollout_ranking
version: novaplan_drake-vlm-v2
system: >-
  You judge candidate videos imagined by a video model for one sub-goal.
user: |-
  Task: $goal
  Sub-goal: $action
  Object that should move: $track_object
  Image 1 is the current scene. Each following image shows one candidate
  rollout as keyframes from left to right (the last keyframe is the final
  frame), and may be followed by that candidate's flow image (tracks of
  the moving points). Score each candidate from 0 to 1 on:
  - correct_object_moved: the object that should move moved, and nothing
    else did;
  - physically_plausible: the object starts to move only once the hand
    touches it and moves only while it does (no telekinesis); nothing
    teleports, warps or passes through another object; one hand only;
  - flow_matches_action: the motion follows the intended action;
  - final_frame_matches_subgoal: the final frame shows the sub-goal done,
    the object resting stably where it should be.
  score is the overall score. success is true only when the rollout
  achieves the sub-goal plausibly; then score >= $success_min_score,
  otherwise score <= $failure_max_score.
  Give exactly one entry per candidate; candidate ids: $candidate_ids.
  Fields: rankings [{candidate_id, success, score, criteria
  {correct_object_moved, physically_plausible, flow_matches_action,
  final_frame_matches_subgoal}, reason}].
