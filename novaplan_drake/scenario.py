"""The scenario schema: which models, drivers, cameras and settings to use.

In the style of Drake's examples/hardware_sim: one dataclass whose fields are
Drake's own config structs plus this project's driver types, loaded with
`yaml_load_typed` in two passes (a named scenario from a file, then a YAML
string of overrides, usually from the command line). Unknown keys are errors.
"""

# N.B. Mutable dataclass defaults are fine here: yaml_load_typed deep-copies.
# ruff: noqa: RUF009

import dataclasses as dc
import math
import typing

from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.parsing import ModelDirective
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import SimulatorConfig
from pydrake.systems.sensors import CameraConfig
from pydrake.visualization import VisualizationConfig

from novaplan_drake.planner_config import PlannerConfig
from novaplan_drake.backends.config import BackendsConfig
from novaplan_drake.resources import find_scenario_file

# The FR3 "ready" configuration that libfranka's examples move to
# (shared/facts/hardware.md section 6).
FR3_Q_READY = [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2,
               math.pi / 4]


@dc.dataclass
class JointImpedanceDriver:
    """Torque control of an arm: tau = K (q_d - q) + D (v_d - v) + g (+ c).

    The defaults are libfranka's joint-impedance example gains
    (examples/joint_impedance_control.cpp, hardware.md section 6).
    """

    # Joint stiffness K, N m / rad.
    stiffness: list[float] = dc.field(
        default_factory=lambda: [600.0, 600.0, 600.0, 600.0, 250.0, 150.0,
                                 50.0])
    # Joint damping D, N m s / rad.
    damping: list[float] = dc.field(
        default_factory=lambda: [50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0])
    # Add the Coriolis and centrifugal terms (as libfranka's example does).
    compensate_coriolis: bool = True
    # Add M(q) * vdot_desired, the inertial feed-forward (off in libfranka's
    # example; on here it halves the tracking error of fast moves).
    feedforward_acceleration: bool = True
    # The model instance whose bodies the controller treats as a rigid
    # payload on the flange (like libfranka's end-effector load setting).
    end_effector_model: str = "robotiq_2f85"
    # The frame the trajectory sources track (the tool centre point).
    tcp_frame: str = "robotiq_2f85::robotiq_tcp"
    # N.B. The controller computes a torque at every plant step (1 kHz by
    # default, FCI's rate).


@dc.dataclass
class GripperDriver:
    """Position control of a parallel gripper with a force limit.

    The command is the opening between the pads in metres; the driver
    rate-limits it to the closing speed and a PD loop inside the plant
    (SAP's implicit PD, stable at any time step) pushes with at most
    `max_force`, as the Robotiq firmware does.
    """

    # Grip force limit, N (the 2F-85 datasheet allows 20-235 N).
    max_force: float = 60.0
    # Finger speed limit, m/s of the opening (datasheet: 0.02-0.15).
    max_speed: float = 0.15
    # PD gains on the finger joint (N/m, N s/m).
    kp: float = 2000.0
    kd: float = 40.0
    # The stroke: the widest opening between the pads, m.
    max_opening: float = 0.085
    # The period of the set-point update, s (the plant's PD runs every
    # plant step in between).
    update_period: float = 0.005
    # The actuated joint; the other finger follows by a coupler constraint.
    actuated_joint: str = "left_finger_joint"
    coupled_joint: str = "right_finger_joint"


@dc.dataclass
class DepthNoiseConfig:
    """A RealSense D455-like depth model applied to a rendered depth image.

    Stereo depth error grows with the square of the distance; the datasheet
    quotes RMS error under 2% at 4 m (hardware.md section 5), so the standard
    deviation is sigma(z) = rms_fraction * z^2 / reference_depth.
    Returns outside [min_depth, max_depth] are holes (NaN), as are a few
    random pixels (the datasheet's fill rate is at least 99%).
    """

    rms_fraction_at_reference: float = 0.02
    reference_depth: float = 4.0
    # The D455 Min-Z at 1280x720 is about 0.52 m; the ideal range ends at 6 m.
    min_depth: float = 0.52
    max_depth: float = 6.0
    # The fraction of valid pixels dropped at random (1 - fill rate).
    dropout_fraction: float = 0.005
    # Seed of the noise; each frame draws from (seed, frame time).
    seed: int = 0
    # False gives the ideal rendered depth (with holes only out of range).
    enabled: bool = True


def d455_camera_config() -> CameraConfig:
    """A RealSense D455 at its default 1280x720 depth profile.

    87 degrees horizontal field of view (hardware.md section 5) with square
    pixels, which gives 56.2 degrees vertical (the datasheet says 58); depth
    is rendered and then passed through the D455 depth model.
    """
    return CameraConfig(width=1280, height=720,
                        focal=CameraConfig.FovDegrees(x=87.0), fps=30.0,
                        clipping_near=0.05, clipping_far=10.0, z_near=0.1,
                        z_far=8.0, rgb=True, depth=True)


@dc.dataclass
class CameraDriver:
    """A camera: Drake's CameraConfig plus the sensor's depth model."""

    camera: CameraConfig = dc.field(default_factory=d455_camera_config)
    depth_noise: DepthNoiseConfig = dc.field(
        default_factory=DepthNoiseConfig)


@dc.dataclass
class WorkspaceBox:
    """An axis-aligned box in the world that the TCP must stay inside."""

    # The lower and upper corners, m. The defaults bound the FR3's reach
    # (855 mm) and keep the TCP 5 mm above the surface the base stands on.
    lower: list[float] = dc.field(default_factory=lambda: [-0.9, -0.9, 0.005])
    upper: list[float] = dc.field(default_factory=lambda: [0.9, 0.9, 1.3])


@dc.dataclass
class SafetyConfig:
    """The command filter and watchdog before the station (safety.py).

    They run in simulation and on hardware alike, so a scenario that is
    refused on the real robot is refused in simulation first.
    """

    # False bypasses the filters (simulation only: hardware refuses it).
    enabled: bool = True
    # The period of the filters' checks, s (FCI's 1 kHz).
    period: float = 0.001
    # Commanded positions must stay this far inside the joint limits, rad.
    joint_position_margin: float = 0.005
    # The fraction of the joint velocity limits a command may use (for its
    # velocity and for the step from the last safe command).
    joint_velocity_fraction: float = 1.0
    # A command (or a hold) this far from the measured position (rad, any
    # joint) is refused; the hold then moves to the measured position.
    max_position_deviation: float = 0.2
    # FR3 Cartesian limits of the TCP (hardware.md section 2).
    max_tcp_translational_speed: float = 3.0  # m/s
    max_tcp_rotational_speed: float = 2.5  # rad/s
    # FR3 torque rate limit, N m / s (hardware.md section 2).
    max_torque_rate: float = 1000.0
    # Report torque-rate shaping as refusals (logged, counted). FCI's own
    # rate limiter shapes torques silently (libfranka's limitRate); the
    # hardware scenarios report it, the simulated ones only shape, since a
    # 1 kHz impedance loop meets the limit in every fast move.
    report_torque_rate: bool = False
    # The TCP must stay inside this box.
    workspace: WorkspaceBox = dc.field(default_factory=WorkspaceBox)
    # Hold position when the upstream's heartbeat has not advanced for
    # this long, s.
    watchdog_timeout: float = 0.05


@dc.dataclass
class FrankaLcmArm:
    """The FR3 over LCM, through RobotLocomotion/drake-franka-driver.

    Gravity is compensated exactly once: FCI adds gravity to every torque
    command, so in torque mode the stack's controller leaves it out, unless
    the driver runs with --remove_gravity_compensation (it then subtracts
    its own estimate first, and the controller must add it). See
    hardware_station.controller_compensates_gravity.
    """

    # The driver's --control_mode: "torque" (this diagram's impedance
    # controller computes the torque) or "position" (FCI's joint impedance
    # tracks the commanded positions).
    control_mode: str = "torque"
    # Whether the driver runs with --remove_gravity_compensation.
    driver_removes_gravity: bool = False
    # The bus (a key of lcm_buses) and the driver's default channels.
    lcm_bus: str = "default"
    command_channel: str = "PANDA_COMMAND"
    status_channel: str = "PANDA_STATUS"
    # The command period, s (FCI runs at 1 kHz).
    command_period: float = 0.001
    # Wall-clock seconds to wait for the first status at initialization
    # (0: do not wait; the loopback tests start both ends together).
    status_wait_timeout: float = 10.0
    # No command is sent while the newest status is older than this (s of
    # diagram time; FCI publishes every 1 ms): commands computed from a
    # stale state are not safe to send.
    max_status_age: float = 0.01


@dc.dataclass
class LcmGripper:
    """The gripper over LCM, with Drake's lcmt_schunk_wsg_command/status.

    The messages carry the opening between the pads in mm and the grip
    force in N; lcm_gripper.py says what the Robotiq-side bridge must do.
    """

    lcm_bus: str = "default"
    command_channel: str = "ROBOTIQ_2F85_COMMAND"
    status_channel: str = "ROBOTIQ_2F85_STATUS"
    # The command and status period, s.
    period: float = 0.02
    # Wall-clock seconds to wait for the first status at initialization.
    status_wait_timeout: float = 0.0


@dc.dataclass
class LcmCamera:
    """A camera whose aligned RGB-D frames arrive as lcmt_image_array.

    The intrinsics are those of the same camera in the scenario's `cameras`
    (its CameraConfig); the images must have that size.
    """

    lcm_bus: str = "default"
    # Empty means Drake's DRAKE_RGBD_CAMERA_IMAGES_<camera name>.
    channel: str = ""
    # The hand-eye calibration: the pose of the colour camera's optical
    # frame C (+z forward, +x right, +y down) in the world W (the FR3 base).
    X_WC: Transform = dc.field(default_factory=Transform)
    # Wall-clock seconds to wait for the first frame at initialization.
    wait_timeout: float = 0.0


@dc.dataclass
class HardwareInterface:
    """How the hardware station reaches the robot (scenario.hardware)."""

    arm: FrankaLcmArm = dc.field(default_factory=FrankaLcmArm)
    gripper: LcmGripper = dc.field(default_factory=LcmGripper)
    # Keyed by the names of the scenario's cameras.
    cameras: dict[str, LcmCamera] = dc.field(default_factory=dict)


def _default_plant_config():
    # SAP is required for the gripper's coupler constraint and implicit PD.
    return MultibodyPlantConfig(time_step=0.001,
                                discrete_contact_approximation="sap",
                                contact_model="point")


def _default_lcm_buses():
    # No LCM traffic in simulation unless a scenario asks for it.
    return {"default": DrakeLcmParams(lcm_url="memq://null")}


@dc.dataclass
class Scenario:
    """Defines the YAML format for a (possibly stochastic) scenario."""

    # The random seed for all stochasticity in the scenario: the initial
    # scene randomisation, sensor noise and model backends.
    random_seed: int = 0

    # The maximum simulation time (in seconds) for programs that just run
    # the station (e.g. the smoke tests).
    simulation_duration: float = math.inf

    # Simulator configuration (integrator and publisher parameters).
    simulator_config: SimulatorConfig = dc.field(
        default_factory=lambda: SimulatorConfig(
            max_step_size=0.01, use_error_control=False,
            accuracy=1.0e-2, publish_every_time_step=False))

    # Plant configuration (time step and contact parameters).
    plant_config: MultibodyPlantConfig = dc.field(
        default_factory=_default_plant_config)

    # All of the fully deterministic elements of the simulation.
    directives: list[ModelDirective] = dc.field(default_factory=list)

    # The name of the arm's model instance in the directives.
    arm_model: str = "fr3"

    # The model the arm's base stands on (empty for none). franka_
    # description's capsule of fr3_link1 reaches 6 cm below the base, into
    # any surface the arm is bolted to; contacts between that surface and
    # fr3_link0/fr3_link1 are filtered.
    arm_mount_model: str = "table"

    # Driver configurations, keyed by model instance name.
    model_drivers: dict[str, typing.Union[
        JointImpedanceDriver, GripperDriver]] = dc.field(
            default_factory=dict)

    # Cameras, keyed by camera name (the exported ports are
    # <name>.rgb_image, <name>.depth_image, ...).
    cameras: dict[str, CameraDriver] = dc.field(default_factory=dict)

    # A map of {bus_name: lcm_params} for LCM transceivers.
    lcm_buses: dict[str, DrakeLcmParams] = dc.field(
        default_factory=_default_lcm_buses)

    # Meshcat (and LCM) visualization. Meshcat is used only when the
    # caller passes one to MakeStation (no server is started behind the
    # user's back: tests and benchmarks build many stations).
    visualization: VisualizationConfig = dc.field(
        default_factory=lambda: VisualizationConfig(
            publish_period=1 / 32, publish_contacts=False,
            enable_alpha_sliders=False, enable_meshcat_creation=False))

    # The arm's initial joint positions (radians); empty keeps the model's
    # defaults from the directives.
    initial_arm_positions: list[float] = dc.field(
        default_factory=lambda: list(FR3_Q_READY))

    # The initial gripper opening in metres.
    initial_gripper_opening: float = 0.085

    # Which implementation serves each model role (video, perception, ...).
    backends: BackendsConfig = dc.field(default_factory=BackendsConfig)

    # True builds the hardware station (LCM to the real FR3, gripper and
    # cameras) instead of the simulated one; the port names are the same.
    hardware: bool = False

    # The LCM channels and calibration the hardware station uses.
    hardware_interface: HardwareInterface = dc.field(
        default_factory=HardwareInterface)

    # The command filter and watchdog (both modes).
    safety: SafetyConfig = dc.field(default_factory=SafetyConfig)

    # The NovaPlan planner's settings (search widths, candidates, attempt
    # bounds; the paper's by default). `novaplan demo --method` and the
    # benchmark's ablations apply their own settings on top.
    planner: PlannerConfig = dc.field(default_factory=PlannerConfig)


class ScenarioError(ValueError):
    """A scenario file or override that cannot be loaded or built."""


def load_scenario(*, filename: str = "scenarios.yaml",
                  scenario_name: str | None = None,
                  scenario_text: str = "{}") -> Scenario:
    """Loads a named scenario from a file, then applies a YAML override.

    `filename` is a path or a file name in the project's `diagrams/` folder.
    With `scenario_name=None` the whole file is the scenario.
    Raises ScenarioError naming the file, scenario and the unknown or bad
    field.
    """
    path = find_scenario_file(filename)
    try:
        result = yaml_load_typed(schema=Scenario, filename=str(path),
                                 child_name=scenario_name,
                                 defaults=Scenario())
    except RuntimeError as error:
        raise ScenarioError(
            f"Cannot load scenario '{scenario_name}' from {path}: {error}"
        ) from error
    try:
        # A map given in the override replaces the file's map (so that
        # `{cameras: {}}` removes the cameras), rather than merging into it.
        result = yaml_load_typed(schema=Scenario, data=scenario_text,
                                 defaults=result, retain_map_defaults=False)
    except RuntimeError as error:
        raise ScenarioError(
            f"Cannot apply the scenario override {scenario_text!r}: {error}"
        ) from error
    return result
