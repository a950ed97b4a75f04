# The scene of `novaplan bench grounding` (novaplan_drake/bench/grounding.py).
#
# The station with three textured 5 cm blocks, and the RGB-D camera moved
# off its stand to a D455 at 1280x720 that looks down at the blocks from
# 0.45-0.7 m (the issue's working range for the grounding accuracy goals).
# The camera pose is given in the world (X_PB with base_frame world): the
# optical frame at (0.85, -0.35, 0.40) m looking at (0.5, -0.05, 0.03) m.
GroundingBench:
  directives:
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
  - add_model:
      name: block_red
      file: package://novaplan_models/scene/block_red.sdf
      default_free_body_pose:
        block_red:
          translation: [0.5, -0.05, 0.0254]
  - add_model:
      name: block_blue
      file: package://novaplan_models/scene/block_blue.sdf
      default_free_body_pose:
        block_blue:
          translation: [0.42, 0.12, 0.0254]
  - add_model:
      name: block_green
      file: package://novaplan_models/scene/block_green.sdf
      default_free_body_pose:
        block_green:
          translation: [0.62, 0.08, 0.0254]
  model_drivers:
    fr3: !JointImpedanceDriver {}
    robotiq_2f85: !GripperDriver {}
  cameras:
    scene_camera:
      camera:
        name: scene_camera
        width: 1280
        height: 720
        # Square pixels: 87 degrees across, 56.2 degrees down.
        focal: !FovDegrees { x: 87.0, y: 56.2 }
        fps: 10.0
        clipping_near: 0.05
        clipping_far: 10.0
        z_near: 0.1
        z_far: 8.0
        rgb: true
        depth: true
        X_PB:
          base_frame: world
          translation: [0.85, -0.35, 0.40]
          rotation: !Rpy { deg: [-128.752, 0.0, 49.399] }
      depth_noise: {}
