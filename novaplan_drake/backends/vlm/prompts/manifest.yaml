# The VLM prompts of novaplan_drake: one file per contract (protocol.py's
# contract names), loaded by contracts.py. Written for this project in the
# spirit of the method's rules, not copied from NovaPlan's code.
#
# Bump `version` whenever any prompt (or a reply schema in contracts.py)
# changes: it is recorded with every run, so that results name the prompts
# they were obtained with. Every contract file repeats the version, so a
# file from another version is refused at load time.
#
# Templates use Python string.Template fields ($goal, $history, ...): the
# fields each contract's caller fills in, plus the constants contracts.py
# adds ($verbs, $finish_text, $finish_object, $fingers,
# $success_min_score, $failure_max_score).
version: novaplan_drake-vlm-v2

# Prepended to every contract's system text.
preamble: >-
  You are the vision-language reasoning module of a robot manipulation
  planner. Every sub-goal you write is first imagined as a video in which
  ONE human hand acts on the scene, and the robot then copies the motion of
  the object, so describe what a single human hand does: never a robot, a
  gripper or two hands. Objects move only while the hand touches them.
  Reply with a single JSON object that follows the requested fields
  exactly, with no prose outside it.

contracts:
  task_structure: task_structure.yaml
  action_proposal: action_proposal.yaml
  video_prompt_extension: video_prompt_extension.yaml
  rollout_ranking: rollout_ranking.yaml
  rollout_score: rollout_score.yaml
  transition_verification: transition_verification.yaml
  recovery_policy: recovery_policy.yaml
  task_complete: task_complete.yaml
