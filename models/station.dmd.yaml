# The station's fixed models: table, FR3 + gripper, camera on a stand.
# Scenarios include it with add_directives (see diagrams/scenarios.yaml).
directives:
- add_directives:
    file: package://novaplan_models/station_arm.dmd.yaml
- add_model:
    name: camera_stand
    file: package://novaplan_models/scene/camera_stand.sdf
- add_weld:
    parent: world
    child: camera_stand::camera_stand_base
    # On the floor beside the table (its top plate is 1.2 m up), so the
    # camera sits 0.55 m above the table top, in front of the arm.
    X_PC:
      translation: [1.0, -0.4, -0.67]
- add_model:
    name: d455
    file: package://novaplan_models/d455/d455.urdf
- add_weld:
    parent: camera_stand::camera_stand_top
    child: d455::d455_bottom_screw
    # Tilted 29 degrees down and turned to look at (0.4, 0, 0.15) above
    # the table, 0.82 m away: the workspace and the arm are in view.
    X_PC:
      rotation: !Rpy { deg: [0.0, 29.0, 146.3] }
