# The station with the D455 clamped low in front of the workspace, facing
# the arm: the block tasks' camera (diagrams/tasks.yaml). From the stand's
# camera (station.dmd.yaml, 0.8-0.9 m from the blocks) a 5 cm block is
# 20-25 px wide at 640x360, too few for tracking it under a hand; NovaPlan's
# own camera looks at its blocks from about 0.6 m at 1280x720.
#
# The colour optical frame is at (1.10, 0.0, 0.50) m in the world, looking
# at (0.50, 0.0, 0.05) m, 0.75 m away and 37 degrees down: a stack of four
# blocks is seen from the side, its layers apart, and the face of a block
# that a hand grasps across the line of sight stays in view. Every point of
# the workspace (x 0.40-0.62, |y| < 0.22, up to a four-block stack) is
# beyond the D455's 0.52 m minimum depth range. The clamp and its frame are
# outside the view and not modelled.
directives:
- add_directives:
    file: package://novaplan_models/station_arm.dmd.yaml
- add_model:
    name: d455
    file: package://novaplan_models/d455/d455.urdf
- add_weld:
    parent: world
    child: d455::d455_bottom_screw
    # X_W,screw = X_W,optical * X_screw,optical^-1 (the URDF's optical
    # frame is 11/-12/15 mm from the screw).
    X_PC:
      translation: [1.1177, -0.0115, 0.4952]
      rotation: !Rpy { deg: [0.0, 36.87, 180.0] }
