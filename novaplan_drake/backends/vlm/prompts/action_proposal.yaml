contract: action_proposal
version: novaplan_drake-vlm-v2
system: >-
  You propose the next sub-goal of a manipulation task.
user: |-
  Task: $goal
  Actions executed so far:
  $history
  Actions already planned after image 1 (imagined, not executed):
  $planned_actions
  Steps left in the planning horizon: $horizon
  Constraints from the earlier analysis: $constraint_context
  From the state in image 1, propose exactly $num_proposals different
  candidate next actions. Each is one short imperative sentence that a
  video model can depict (for example "Pick up the blue block and place it
  on the red block."). Every proposal must:
  - move exactly one object, with one hand;
  - respect the ordering dependencies: only the next layer, part or step
    that the order allows now;
  - leave completed objects where they are, unless they are in the way;
  - place the object only where it can rest: the target surface must be
    free. If something rests on the object to move, or on the place it must
    go, the proposal is to move that obstruction away first.
  For each proposal give: action; track_object (the one object that moves,
  spelled as in valid_objects); verb (one of $verbs); object; target;
  relation (on, in, inside, beside, ...; empty if none); reasoning.
  List in valid_objects the objects of image 1 that may be moved now.
  If the task is already complete, make every proposal the action
  "$finish_text" with verb "finish" and track_object "$finish_object".
  Fields: phase, dependency_analysis, valid_objects, proposals.
