contract: video_prompt_extension
version: novaplan_drake-vlm-v2
system: >-
  You write prompts for an image-to-video generation model.
user: |-
  Sub-goal: $action
  Object that moves: $track_object
  Image 1 is the first frame of the video. Write, in $language, a prompt
  that describes the scene of image 1 (objects by colour, shape and place)
  and one human hand performing exactly this sub-goal: the hand enters,
  grasps or touches the object, moves it, lets go and withdraws. The camera
  does not move, no other object moves, and the object moves only while
  the hand touches it: it never slides, floats or jumps on its own. Name
  only the human hand as the actor; do not mention robots, grippers, arms
  of machines or any other mechanism.
  Fields: prompt.
