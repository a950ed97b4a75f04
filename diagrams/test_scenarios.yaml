# Scenarios the tests keep valid (as Drake's hardware_sim does).

# The schema's defaults must always build: an empty world.
Defaults: {}

# One example of every top-level option.
OneOfEverything:
  random_seed: 7
  simulation_duration: 0.0625
  simulator_config:
    max_step_size: 0.01
    use_error_control: false
    target_realtime_rate: 0.0
    publish_every_time_step: false
  plant_config:
    time_step: 0.001
    discrete_contact_approximation: sap
    contact_model: point
  directives:
  - add_directives:
      file: package://novaplan_models/station.dmd.yaml
  - add_model:
      name: block_green
      file: package://novaplan_models/scene/block_green.sdf
      default_free_body_pose:
        block_green:
          translation: [0.45, 0.0, 0.0254]
          rotation: !Rpy { deg: [0.0, 0.0, 20.0] }
  arm_model: fr3
  arm_mount_model: table
  model_drivers:
    fr3: !JointImpedanceDriver
      stiffness: [600, 600, 600, 600, 250, 150, 50]
      damping: [50, 50, 50, 50, 30, 25, 15]
      compensate_coriolis: true
      feedforward_acceleration: false
      end_effector_model: robotiq_2f85
      tcp_frame: robotiq_2f85::robotiq_tcp
    robotiq_2f85: !GripperDriver
      max_force: 40.0
      max_speed: 0.1
      kp: 2000.0
      kd: 40.0
      max_opening: 0.085
      update_period: 0.005
      actuated_joint: left_finger_joint
      coupled_joint: right_finger_joint
  cameras:
    scene_camera:
      camera:
        name: scene_camera
        width: 320
        height: 180
        focal: !FovDegrees { x: 87.0 }
        fps: 16.0
        rgb: true
        depth: true
        label: true
        X_PB:
          base_frame: d455::d455_color_optical
      depth_noise:
        rms_fraction_at_reference: 0.02
        reference_depth: 4.0
        min_depth: 0.52
        max_depth: 6.0
        dropout_fraction: 0.01
        seed: 3
        enabled: true
  lcm_buses:
    default:
      lcm_url: memq://null
  visualization:
    publish_period: 0.05
    publish_contacts: false
  initial_arm_positions: [0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.785]
  initial_gripper_opening: 0.05
  hardware: false
  # Used only with hardware: true (see diagrams/hardware.yaml).
  hardware_interface: {}
  safety:
    enabled: true
    period: 0.001
    joint_position_margin: 0.005
    joint_velocity_fraction: 1.0
    max_position_deviation: 0.2
    max_tcp_translational_speed: 3.0
    max_tcp_rotational_speed: 2.5
    max_torque_rate: 1000.0
    report_torque_rate: false
    workspace:
      lower: [-0.2, -0.5, 0.0]
      upper: [0.9, 0.5, 1.0]
    watchdog_timeout: 0.05
  backends:
    video: !TwinVideoConfig
      width: 320
      height: 180
      severity: clean
    depth: !EmbeddedDepthConfig {}
    segmenter: !EmbeddedSegmenterConfig {}
    point_tracker: !LucasKanadeConfig {}
    hand: !EmbeddedHandPoseConfig {}
    grasp: {}
    vlm:
      backend: embedded
  planner:
    planning_mode: greedy
    beam_width: 1
    execution_candidates: 4
    max_attempts_per_step: 2
