# The station's table and arm: FR3 + Robotiq 2F-85, no camera. station.dmd.yaml
# adds the D455 on its floor stand; station_front_camera.dmd.yaml the D455
# clamped low in front of the workspace (the block tasks).
directives:
- add_model:
    name: table
    file: package://novaplan_models/scene/table.sdf
- add_weld:
    parent: world
    child: table::table_top
    # The table top spans x in [-0.2, 1.2], y in [-0.5, 0.5].
    X_PC:
      translation: [0.5, 0.0, 0.0]
- add_model:
    name: fr3
    file: package://novaplan_models/fr3/fr3.urdf
- add_weld:
    parent: world
    child: fr3::fr3_link0
- add_model:
    name: robotiq_2f85
    file: package://novaplan_models/robotiq_2f85/robotiq_2f85.urdf
- add_weld:
    parent: fr3::fr3_link8
    child: robotiq_2f85::robotiq_mount
    # As the Franka Hand is mounted: yawed -45 degrees about the flange
    # axis, so the fingers close along world y at the ready posture.
    X_PC:
      rotation: !Rpy { deg: [0.0, 0.0, -45.0] }
