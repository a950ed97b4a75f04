# FR3 hardware scenarios: the same station, models and drivers as
# scenarios.yaml's Station, with `hardware: true`, so MakeStation builds the
# hardware station (novaplan_drake/hardware_station.py): the arm through
# RobotLocomotion/drake-franka-driver, the gripper through a bridge that
# speaks Drake's Schunk WSG messages (novaplan_drake/lcm_gripper.py), the
# camera as lcmt_image_array. Load one with
#   load_scenario(filename="hardware.yaml", scenario_name="FR3Hardware")
#
# Start the driver on the robot's computer first, e.g.
#   franka_driver --robot_ip_address=172.16.0.2 --control_mode=torque \
#     --lcm_url="udpm://239.241.129.92:20185?ttl=0" --expire_sec=0.05
# and run the diagram with a real-time simulator (target_realtime_rate 1).
# The tests replace the bus with memq:// (no network traffic).

# The robot in torque mode: this diagram's joint impedance controller
# computes the torques, and FCI adds gravity (so the controller does not).
FR3Hardware: &FR3Hardware
  hardware: true
  directives:
  # The models describe the robot to the controller (the arm, the
  # gripper's mass on the flange, the TCP); nothing is simulated.
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
  model_drivers:
    fr3: !JointImpedanceDriver {}
    robotiq_2f85: !GripperDriver {}
  cameras:
    scene_camera:
      camera:
        # The intrinsics of the frames the camera bridge publishes: a D455
        # at its 640x360 profile, depth aligned to the colour camera.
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
  lcm_buses:
    default:
      # The robot's LCM bus (the driver's --lcm_url); a placeholder for
      # yours. Tests override it with memq://.
      lcm_url: udpm://239.241.129.92:20185?ttl=0
  hardware_interface:
    arm: &Arm
      control_mode: torque
      # Set true when the driver runs with --remove_gravity_compensation.
      driver_removes_gravity: false
      lcm_bus: default
      command_channel: PANDA_COMMAND
      status_channel: PANDA_STATUS
      command_period: 0.001
      status_wait_timeout: 10.0
      max_status_age: 0.01
    gripper: &Gripper
      lcm_bus: default
      command_channel: ROBOTIQ_2F85_COMMAND
      status_channel: ROBOTIQ_2F85_STATUS
      period: 0.02
      status_wait_timeout: 5.0
    cameras: &Cameras
      scene_camera:
        lcm_bus: default
        channel: DRAKE_RGBD_CAMERA_IMAGES_scene_camera
        # The hand-eye calibration X_WC. These numbers are the camera's
        # nominal pose in models/station.dmd.yaml (a test checks that they
        # agree); replace them with your calibration.
        X_WC:
          translation: [0.9923463, -0.38107274, 0.53722788]
          rotation: !Rpy { deg: [-119.0, 0.0, 56.3] }
        wait_timeout: 5.0
  safety:
    enabled: true
    report_torque_rate: true
    workspace:
      # Over the table top (x in [-0.2, 1.2], y in [-0.5, 0.5]) within
      # reach; the TCP (the pad centre) stays 22 mm up, so the fingertips,
      # 21.3 mm beyond it, stay above the table.
      lower: [-0.2, -0.5, 0.022]
      upper: [0.9, 0.5, 1.0]

# The robot in position mode: FCI's joint impedance tracks the filtered
# joint positions (run the driver with --control_mode=position).
FR3HardwarePosition:
  <<: *FR3Hardware
  hardware_interface:
    arm:
      <<: *Arm
      control_mode: position
    gripper: *Gripper
    cameras: *Cameras
