# Scenarios for the novaplan_drake station, in the style of Drake's
# examples/hardware_sim/example_scenarios.yaml. Load one with
#   novaplan station run --scenario-name Station --scenario-text '{...}'
# or load_scenario(filename="scenarios.yaml", scenario_name="Station").

# The station: a table, the FR3 with a Robotiq 2F-85-like gripper, and a
# D455-like RGB-D camera on a stand looking at the workspace. The arm's base
# (fr3_link0) is at the world origin on the table top (z = 0).
Station: &Station
  directives:
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
  model_drivers:
    fr3: !JointImpedanceDriver {}
    robotiq_2f85: !GripperDriver {}
  cameras:
    scene_camera:
      camera:
        name: scene_camera
        # A D455 at its 640x360 profile, 10 Hz (the CameraDriver default is
        # the D455's 1280x720 at 30 Hz; see StationHighRes); 87 degrees
        # horizontal field of view with square pixels gives 56.2 degrees
        # vertical (the datasheet says 58).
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

# The same station with the camera at the D455's default 1280x720, 30 Hz.
StationHighRes:
  <<: *Station
  cameras:
    scene_camera:
      camera:
        name: scene_camera
        X_PB:
          base_frame: d455::d455_color_optical

# The scripted pick-and-place: the station plus one textured block on the
# table (the demo sets its seeded start pose) and three more as clutter.
PickPlace:
  <<: *Station
  directives:
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
  - add_model:
      name: block_red
      file: package://novaplan_models/scene/block_red.sdf
      default_free_body_pose:
        block_red:
          translation: [0.5, -0.15, 0.0254]
  - add_model:
      name: block_blue
      file: package://novaplan_models/scene/block_blue.sdf
      default_free_body_pose:
        block_blue:
          translation: [0.65, 0.3, 0.0254]
