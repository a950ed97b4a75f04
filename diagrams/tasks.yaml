# The benchmark tasks' scenes (the tasks in novaplan_drake/tasks set the
# seeded initial poses of the objects; the poses here are only defaults).

# Four-layer block stacking with NovaPlan's 2-inch blocks.
Stacking:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: block_red
      file: package://novaplan_models/scene/block_red.sdf
      default_free_body_pose: {block_red: {translation: [0.45, -0.15, 0.0254]}}
  - add_model:
      name: block_green
      file: package://novaplan_models/scene/block_green.sdf
      default_free_body_pose: {block_green: {translation: [0.45, 0.15, 0.0254]}}
  - add_model:
      name: block_blue
      file: package://novaplan_models/scene/block_blue.sdf
      default_free_body_pose: {block_blue: {translation: [0.6, -0.15, 0.0254]}}
  - add_model:
      name: block_yellow
      file: package://novaplan_models/scene/block_yellow.sdf
      default_free_body_pose: {block_yellow: {translation: [0.6, 0.15, 0.0254]}}
  model_drivers:
    fr3: !JointImpedanceDriver {}
    robotiq_2f85: !GripperDriver {}
  cameras:
    scene_camera:
      camera:
        name: scene_camera
        # A D455 mode (848x480 at 87 x 58 degrees): the blocks are
        # 40-60 px wide, at a third of the 1280x720 render cost.
        width: 848
        height: 480
        focal: !FovDegrees { x: 87.0 }
        fps: 10.0
        clipping_near: 0.05
        clipping_far: 10.0
        z_near: 0.1
        z_far: 8.0
        rgb: true
        depth: true
        X_PB:
          base_frame: d455::d455_color_optical
      depth_noise: {}
  # The twin imagines at the camera's resolution (the grounding tracks
  # the blocks in the video's pixels).
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# The scenarios below share their drivers and camera (YAML anchors defined
# in Sorting). Positions given here are defaults only: each task in
# novaplan_drake/tasks sets its seeded initial scene. Welded models (the
# cabinet, the assembly board) are placed here or by their own SDF, as the
# comments say, and are the same on every seed.

# NovaPlan's colour sorting: "Put each block into the container of the
# matching color." The yellow container is the low-tolerance slot.
Sorting:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: block_red
      file: package://novaplan_models/scene/block_red.sdf
      default_free_body_pose: {block_red: {translation: [0.42, -0.15, 0.0254]}}
  - add_model:
      name: block_blue
      file: package://novaplan_models/scene/block_blue.sdf
      default_free_body_pose: {block_blue: {translation: [0.42, 0.0, 0.0254]}}
  - add_model:
      name: block_yellow
      file: package://novaplan_models/scene/block_yellow.sdf
      default_free_body_pose: {block_yellow: {translation: [0.42, 0.15, 0.0254]}}
  - add_model:
      name: bin_red
      file: package://novaplan_models/scene/bin_red.sdf
      default_free_body_pose: {bin_red: {translation: [0.62, -0.21, 0.0]}}
  - add_model:
      name: bin_blue
      file: package://novaplan_models/scene/bin_blue.sdf
      default_free_body_pose: {bin_blue: {translation: [0.62, 0.0, 0.0]}}
  - add_model:
      name: slot_yellow
      file: package://novaplan_models/scene/slot_yellow.sdf
      default_free_body_pose: {slot_yellow: {translation: [0.62, 0.21, 0.0]}}
  model_drivers: &task_drivers
    fr3: !JointImpedanceDriver {}
    robotiq_2f85: !GripperDriver {}
  cameras: &task_cameras
    scene_camera:
      camera:
        name: scene_camera
        # A D455 mode (848x480 at 87 x 58 degrees): the blocks are
        # 40-60 px wide, at a third of the 1280x720 render cost.
        width: 848
        height: 480
        focal: !FovDegrees { x: 87.0 }
        fps: 10.0
        clipping_near: 0.05
        clipping_far: 10.0
        z_near: 0.1
        z_far: 8.0
        rgb: true
        depth: true
        X_PB:
          base_frame: d455::d455_color_optical
      depth_noise: {}
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaPlan's hidden-object search: the blue block is in one of the two
# drawers (the seed chooses); put it on top of the cabinet. The cabinet
# welds itself and its drawers slide on joints to the world, all placed by
# their SDFs (author_models.py CABINET_XY: x 0.40, y 0, front at x 0.51).
Search:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: cabinet
      file: package://novaplan_models/scene/cabinet.sdf
  - add_model:
      name: drawer_left
      file: package://novaplan_models/scene/drawer_left.sdf
  - add_model:
      name: drawer_right
      file: package://novaplan_models/scene/drawer_right.sdf
  - add_model:
      name: block_blue
      file: package://novaplan_models/scene/block_blue.sdf
      default_free_body_pose: {block_blue: {translation: [0.455, 0.0875, 0.0434]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# FMB-like multi-object multi-stage assembly: the round, square and
# hexagonal pegs into the red board, in the order the instruction gives. The
# board is clamped (welded) at x 0.60, y 0.
Assembly:
  directives: &assembly_directives
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: board_red
      file: package://novaplan_models/scene/board_red.sdf
  - add_weld:
      parent: world
      child: board_red::board_red
      X_PC:
        translation: [0.60, 0.0, 0.0]
  - add_model:
      name: peg_yellow
      file: package://novaplan_models/scene/peg_yellow.sdf
      default_free_body_pose: {peg_yellow: {translation: [0.42, -0.15, 0.0]}}
  - add_model:
      name: peg_blue
      file: package://novaplan_models/scene/peg_blue.sdf
      default_free_body_pose: {peg_blue: {translation: [0.42, 0.0, 0.0]}}
  - add_model:
      name: peg_green
      file: package://novaplan_models/scene/peg_green.sdf
      default_free_body_pose: {peg_green: {translation: [0.42, 0.15, 0.0]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# The assembly's recovery variant: the same scene, but the task starts the
# yellow (round) peg jammed, tilted ~18 degrees in the mouth of its hole.
AssemblyJammed:
  directives: *assembly_directives
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaFlow's mug hanging: the red mug onto the arm of the blue rack.
HangMug:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: mug_red
      file: package://novaplan_models/scene/mug_red.sdf
      default_free_body_pose: {mug_red: {translation: [0.45, -0.12, 0.0]}}
  - add_model:
      name: rack_blue
      file: package://novaplan_models/scene/rack_blue.sdf
      default_free_body_pose: {rack_blue: {translation: [0.62, 0.12, 0.0]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaFlow's (yellow) block insertion: through the square hole in the lid
# of the purple shape-sorter box.
Insertion:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: block_yellow
      file: package://novaplan_models/scene/block_yellow.sdf
      default_free_body_pose: {block_yellow: {translation: [0.42, -0.1, 0.0254]}}
  - add_model:
      name: box_purple
      file: package://novaplan_models/scene/box_purple.sdf
      default_free_body_pose: {box_purple: {translation: [0.62, 0.08, 0.0]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaFlow's cup on saucer.
CupSaucer:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: cup_green
      file: package://novaplan_models/scene/cup_green.sdf
      default_free_body_pose: {cup_green: {translation: [0.43, -0.1, 0.0]}}
  - add_model:
      name: saucer_yellow
      file: package://novaplan_models/scene/saucer_yellow.sdf
      default_free_body_pose: {saucer_yellow: {translation: [0.6, 0.1, 0.0]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaFlow's drawer opening: pull the right drawer of the cabinet open (the
# cabinet of Search, with a distractor block on its top).
OpenDrawer:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: cabinet
      file: package://novaplan_models/scene/cabinet.sdf
  - add_model:
      name: drawer_left
      file: package://novaplan_models/scene/drawer_left.sdf
  - add_model:
      name: drawer_right
      file: package://novaplan_models/scene/drawer_right.sdf
  - add_model:
      name: block_orange
      file: package://novaplan_models/scene/block_orange.sdf
      default_free_body_pose: {block_orange: {translation: [0.40, 0.08, 0.1254]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}

# NovaFlow's plant watering: tilt the blue watering can so its spout is
# over the plant for a while (the task observes the episode).
WaterPlant:
  directives:
  - add_directives:
      file: package://novaplan_models/station_front_camera.dmd.yaml
  - add_model:
      name: can_blue
      file: package://novaplan_models/scene/can_blue.sdf
      default_free_body_pose: {can_blue: {translation: [0.43, -0.12, 0.0]}}
  - add_model:
      name: plant
      file: package://novaplan_models/scene/plant.sdf
      default_free_body_pose: {plant: {translation: [0.62, 0.1, 0.0]}}
  model_drivers: *task_drivers
  cameras: *task_cameras
  backends:
    video: !TwinVideoConfig {width: 848, height: 480}
