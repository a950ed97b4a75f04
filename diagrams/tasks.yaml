# The benchmark tasks' scenes (the tasks in novaplan_drake/tasks set the
# seeded initial poses of the objects; the poses here are only defaults).

# Four-layer block stacking with NovaPlan's 2-inch blocks.
Stacking:
  directives:
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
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
        width: 640
        height: 360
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
