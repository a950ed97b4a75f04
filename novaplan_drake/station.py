"""The simulated station: FR3 + gripper + RGB-D cameras, from a scenario.

`MakeStation(scenario, meshcat)` reads top to bottom as the recipe of the
diagram, in the style of Drake's hardware_sim and manipulation's
MakeHardwareStation. The station exports the same port names the hardware
station will (shared/DESIGN.md section 2):

  inputs:  fr3.actuation (joint torques), gripper.position (pad opening, m)
  outputs: fr3.state_estimated, fr3.position_measured, fr3.velocity_estimated,
           gripper.state (opening m, opening rate m/s),
           <camera>.rgb_image, <camera>.depth_image, <camera>.body_pose_in_world

Ground truth stays inside: the plant is reachable only as the subsystem
named "plant", which benchmark success predicates (and nothing above the
station) may read.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    CollisionFilterDeclaration,
    GeometrySet,
    MakeRenderEngineVtk,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import (
    FlattenModelDirectives,
    ModelDirectives,
    Parser,
    ProcessModelDirectives,
)
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    DiscreteContactApproximation,
    MultibodyPlant,
)
from pydrake.multibody.tree import (
    ModelInstanceIndex,
    PdControllerGains,
    ScopedName,
    SpatialInertia,
)
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.lcm import ApplyLcmBusConfig
from pydrake.systems.primitives import Demultiplexer, ZeroOrderHold
from pydrake.systems.sensors import (
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
    RgbdSensor,
)
from pydrake.visualization import ApplyVisualizationConfig

from novaplan_drake.controllers import ArmControlModel, make_arm_control_model
from novaplan_drake.gripper import (
    GripperPositionDriver,
    finger_position_for_opening,
)
from novaplan_drake.resources import configure_parser
from novaplan_drake.scenario import (
    GripperDriver,
    JointImpedanceDriver,
    Scenario,
    ScenarioError,
)
from novaplan_drake.sensors import DepthSensorModel

# Port names shared by the simulated and the hardware station.
GRIPPER_PORT_PREFIX = "gripper"


def _find_driver(scenario: Scenario, driver_type):
    for name, driver in scenario.model_drivers.items():
        if isinstance(driver, driver_type):
            return name, driver
    return None, None


def _model_instance(plant: MultibodyPlant, name: str, what: str):
    if not plant.HasModelInstanceNamed(name):
        known = sorted(plant.GetModelInstanceName(ModelInstanceIndex(i))
                       for i in range(plant.num_model_instances()))
        raise ScenarioError(f"{what} names model instance '{name}', which "
                            f"the directives do not add (known: {known})")
    return plant.GetModelInstanceByName(name)


def _process_directives(scenario: Scenario, plant: MultibodyPlant):
    parser = configure_parser(Parser(plant))
    try:
        return ProcessModelDirectives(
            directives=ModelDirectives(directives=scenario.directives),
            plant=plant, parser=parser)
    except Exception as error:  # Drake raises RuntimeError / ValueError.
        raise ScenarioError(f"Cannot process the scenario's model "
                            f"directives: {error}") from error


def check_joint_positions(plant: MultibodyPlant, model_instance, q,
                          what: str) -> np.ndarray:
    """Returns q as an array, or raises naming the joint out of its limits."""
    q = np.asarray(q, dtype=float)
    lower = plant.GetPositionLowerLimits()
    upper = plant.GetPositionUpperLimits()
    joints = [plant.get_joint(index)
              for index in plant.GetJointIndices(model_instance)
              if plant.get_joint(index).num_positions() == 1]
    if q.size != len(joints):
        raise ScenarioError(f"{what} has {q.size} entries but "
                            f"{plant.GetModelInstanceName(model_instance)} "
                            f"has {len(joints)} joints")
    for value, joint in zip(q, joints):
        start = joint.position_start()
        if not lower[start] <= value <= upper[start]:
            raise ScenarioError(
                f"{what}: {joint.name()} = {value:.4f} rad is outside its "
                f"limits [{lower[start]:.4f}, {upper[start]:.4f}]")
    return q


def _configure_gripper_actuator(plant, model_instance, config: GripperDriver):
    joint = plant.GetJointByName(config.actuated_joint, model_instance)
    actuators = [plant.get_joint_actuator(index)
                 for index in plant.GetJointActuatorIndices()
                 if plant.get_joint_actuator(index).joint().index()
                 == joint.index()]
    if len(actuators) != 1:
        raise ScenarioError(f"GripperDriver: joint '{config.actuated_joint}' "
                            f"has {len(actuators)} actuators, expected 1")
    (actuator,) = actuators
    actuator.set_controller_gains(PdControllerGains(p=config.kp,
                                                    d=config.kd))
    # The PD force is clipped to the effort limit: that is the grip force.
    actuator.set_effort_limit(config.max_force)


def _filter_arm_mount_collisions(plant, scene_graph, arm, mount):
    base_geometries = GeometrySet()
    for name in ("fr3_link0", "fr3_link1"):
        base_geometries.Add(plant.GetCollisionGeometriesForBody(
            plant.GetBodyByName(name, arm)))
    mount_geometries = GeometrySet()
    for body_index in plant.GetBodyIndices(mount):
        mount_geometries.Add(plant.GetCollisionGeometriesForBody(
            plant.get_body(body_index)))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(base_geometries,
                                                    mount_geometries))


def _filter_gripper_arm_collisions(plant, scene_graph, arm, gripper,
                                   flange_body_names):
    # The gripper is bolted to the flange: its base and the wrist links
    # always touch, which is not a contact worth simulating.
    gripper_geometries = GeometrySet()
    for body_index in plant.GetBodyIndices(gripper):
        gripper_geometries.Add(plant.GetCollisionGeometriesForBody(
            plant.get_body(body_index)))
    wrist_geometries = GeometrySet()
    for name in flange_body_names:
        wrist_geometries.Add(plant.GetCollisionGeometriesForBody(
            plant.GetBodyByName(name, arm)))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(gripper_geometries,
                                                    wrist_geometries))


def _add_camera(builder, plant, scene_graph, name, camera_driver):
    camera = camera_driver.camera
    if not scene_graph.HasRenderer(camera.renderer_name):
        scene_graph.AddRenderer(camera.renderer_name,
                                MakeRenderEngineVtk(RenderEngineVtkParams()))
    base_frame_name = camera.X_PB.base_frame or "world"
    try:
        if base_frame_name == "world":
            frame = plant.world_frame()
        else:
            scoped = ScopedName.Parse(base_frame_name)
            frame = plant.GetFrameByName(
                scoped.get_element(),
                plant.GetModelInstanceByName(scoped.get_namespace()))
    except Exception as error:
        raise ScenarioError(f"cameras.{name}.camera.X_PB.base_frame: cannot "
                            f"find frame '{base_frame_name}': {error}")
    X_BodySensor = (frame.GetFixedPoseInBodyFrame()
                    @ camera.X_PB.GetDeterministicValue())
    color_camera, depth_camera = camera.MakeCameras()
    sensor = RgbdSensor(
        parent_id=plant.GetBodyFrameIdOrThrow(frame.body().index()),
        X_PB=X_BodySensor, color_camera=color_camera,
        depth_camera=depth_camera)
    sensor = builder.AddNamedSystem(f"{name}.rgbd_sensor", sensor)
    builder.Connect(scene_graph.get_query_output_port(),
                    sensor.query_object_input_port())
    # Zero-order holds make the camera render once per frame period, as a
    # real camera delivers frames at its rate. (Drake's RgbdSensorDiscrete
    # would also hold the 16-bit depth image, which costs a second depth
    # render per frame that nothing here reads.)
    period = 1.0 / camera.fps
    color_hold = builder.AddNamedSystem(
        f"{name}.color_hold", ZeroOrderHold(
            period, AbstractValue.Make(ImageRgba8U(camera.width,
                                                   camera.height)),
            offset_sec=camera.capture_offset))
    builder.Connect(sensor.color_image_output_port(),
                    color_hold.get_input_port())
    depth_hold = builder.AddNamedSystem(
        f"{name}.depth_hold", ZeroOrderHold(
            period, AbstractValue.Make(ImageDepth32F(camera.width,
                                                     camera.height)),
            offset_sec=camera.capture_offset))
    # The depth model sits before its hold, so noise is drawn once per
    # frame, at the capture time.
    depth_model = builder.AddNamedSystem(
        f"{name}.depth_model",
        DepthSensorModel(camera_driver.depth_noise, camera.width,
                         camera.height))
    builder.Connect(sensor.depth_image_32F_output_port(),
                    depth_model.get_input_port())
    builder.Connect(depth_model.get_output_port(),
                    depth_hold.get_input_port())
    builder.ExportOutput(color_hold.get_output_port(), f"{name}.rgb_image")
    builder.ExportOutput(depth_hold.get_output_port(),
                         f"{name}.depth_image")
    builder.ExportOutput(sensor.body_pose_in_world_output_port(),
                         f"{name}.body_pose_in_world")
    if camera.label:
        label_hold = builder.AddNamedSystem(
            f"{name}.label_hold", ZeroOrderHold(
                period, AbstractValue.Make(ImageLabel16I(camera.width,
                                                         camera.height)),
                offset_sec=camera.capture_offset))
        builder.Connect(sensor.label_image_output_port(),
                        label_hold.get_input_port())
        builder.ExportOutput(label_hold.get_output_port(),
                             f"{name}.label_image")


def MakeStation(scenario: Scenario, meshcat=None) -> Diagram:
    """Builds the station diagram described by `scenario`: the simulated
    one, or with `scenario.hardware` the hardware station (LCM to the real
    robot, hardware_station.MakeHardwareStation), with the same ports."""
    if scenario.hardware:
        # Imported here: hardware_station builds on this module.
        from novaplan_drake.hardware_station import MakeHardwareStation
        return MakeHardwareStation(scenario, meshcat)
    builder = DiagramBuilder()

    # Create the multibody plant and scene graph.
    plant, scene_graph = AddMultibodyPlant(
        config=scenario.plant_config, builder=builder)

    # Add the models.
    _process_directives(scenario, plant)

    # Pre-finalize driver settings: gains and force limits of PD actuators.
    gripper_name, gripper_driver = _find_driver(scenario, GripperDriver)
    if gripper_driver is not None:
        gripper = _model_instance(plant, gripper_name, "model_drivers")
        _configure_gripper_actuator(plant, gripper, gripper_driver)

    # Now the plant is complete.
    plant.Finalize()

    arm_name, arm_driver = _find_driver(scenario, JointImpedanceDriver)
    has_arm = arm_driver is not None or plant.HasModelInstanceNamed(
        scenario.arm_model)
    if arm_driver is not None and arm_name != scenario.arm_model:
        raise ScenarioError(f"model_drivers: the JointImpedanceDriver is for "
                            f"'{arm_name}' but arm_model is "
                            f"'{scenario.arm_model}'")
    arm = (_model_instance(plant, scenario.arm_model, "arm_model")
           if has_arm else None)

    # Initial conditions.
    if arm is not None and scenario.initial_arm_positions:
        q0 = check_joint_positions(plant, arm, scenario.initial_arm_positions,
                                   "initial_arm_positions")
        plant.SetDefaultPositions(arm, q0)
    if gripper_driver is not None:
        q_finger = finger_position_for_opening(
            scenario.initial_gripper_opening, gripper_driver.max_opening)
        plant.SetDefaultPositions(gripper, [q_finger, q_finger])
    if arm is not None and gripper_driver is not None:
        _filter_gripper_arm_collisions(plant, scene_graph, arm, gripper,
                                       ["fr3_link6", "fr3_link7",
                                        "fr3_link8"])

    if arm is not None and scenario.arm_mount_model:
        mount = _model_instance(plant, scenario.arm_mount_model,
                                "arm_mount_model")
        _filter_arm_mount_collisions(plant, scene_graph, arm, mount)

    # LCM buses (memq://null unless the scenario asks for a real bus).
    lcm_buses = ApplyLcmBusConfig(lcm_buses=scenario.lcm_buses,
                                  builder=builder)

    # The arm: torque input and measured state outputs.
    if arm is not None:
        prefix = scenario.arm_model
        builder.ExportInput(plant.get_actuation_input_port(arm),
                            f"{prefix}.actuation")
        builder.ExportOutput(plant.get_state_output_port(arm),
                             f"{prefix}.state_estimated")
        num_joints = plant.num_positions(arm)
        demux = builder.AddNamedSystem(f"{prefix}.state_demux",
                                       Demultiplexer([num_joints,
                                                      num_joints]))
        builder.Connect(plant.get_state_output_port(arm),
                        demux.get_input_port())
        builder.ExportOutput(demux.get_output_port(0),
                             f"{prefix}.position_measured")
        builder.ExportOutput(demux.get_output_port(1),
                             f"{prefix}.velocity_estimated")

    # The gripper driver: opening command in, opening state out.
    if gripper_driver is not None:
        driver = builder.AddNamedSystem(
            f"{GRIPPER_PORT_PREFIX}.driver",
            GripperPositionDriver(gripper_driver,
                                  scenario.initial_gripper_opening,
                                  period=gripper_driver.update_period))
        builder.Connect(plant.get_state_output_port(gripper),
                        driver.GetInputPort("finger_state"))
        builder.Connect(driver.GetOutputPort("finger_desired_state"),
                        plant.get_desired_state_input_port(gripper))
        builder.ExportInput(driver.GetInputPort("opening_command"),
                            f"{GRIPPER_PORT_PREFIX}.position")
        builder.ExportOutput(driver.GetOutputPort("gripper_state"),
                             f"{GRIPPER_PORT_PREFIX}.state")

    # Cameras.
    for name, camera_driver in scenario.cameras.items():
        _add_camera(builder, plant, scene_graph, name, camera_driver)

    # Visualization (Meshcat and, when a bus is configured, LCM).
    ApplyVisualizationConfig(scenario.visualization, builder,
                             lcm_buses=lcm_buses, plant=plant,
                             scene_graph=scene_graph, meshcat=meshcat)

    # Ground-truth ports for benchmark predicates and visualisers only.
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")

    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


def MakeModelPlant(scenario: Scenario) -> MultibodyPlant:
    """The scenario's models in a plant that is never simulated.

    The hardware station has no simulator, but the controller's model of
    the arm and its payload still comes from the scenario's directives; the
    gripper starts at the initial opening, as in the simulated station.
    """
    plant = MultibodyPlant(time_step=scenario.plant_config.time_step)
    # The gripper's mimic joint becomes a coupler constraint, which needs
    # SAP even though this plant is never stepped.
    plant.set_discrete_contact_approximation(
        DiscreteContactApproximation.kSap)
    _process_directives(scenario, plant)
    plant.Finalize()
    gripper_name, gripper_driver = _find_driver(scenario, GripperDriver)
    if gripper_driver is not None:
        gripper = _model_instance(plant, gripper_name, "model_drivers")
        q_finger = finger_position_for_opening(
            scenario.initial_gripper_opening, gripper_driver.max_opening)
        plant.SetDefaultPositions(gripper, [q_finger, q_finger])
    return plant


def station_plant(station: Diagram) -> MultibodyPlant:
    """The station's plant (ground truth: for predicates and tests only)."""
    return station.GetSubsystemByName("plant")


def MakeArmControlModel(scenario: Scenario,
                        station: Diagram) -> ArmControlModel:
    """The controller's model of the arm for this station's scenario.

    The end effector becomes one rigid payload about the flange, computed at
    the station's default configuration; the TCP frame is read from the
    gripper model. Nothing here depends on the simulated state.
    """
    # The hardware station has no plant: use the scenario's models.
    plant = (station_plant(station) if station.HasSubsystemNamed("plant")
             else MakeModelPlant(scenario))
    context = plant.CreateDefaultContext()
    arm = _model_instance(plant, scenario.arm_model, "arm_model")
    _, driver = _find_driver(scenario, JointImpedanceDriver)
    driver = driver or JointImpedanceDriver()
    flange = plant.GetBodyByName("fr3_link8", arm)
    base = plant.GetBodyByName("fr3_link0", arm)
    payload_bodies = []
    if plant.HasModelInstanceNamed(driver.end_effector_model):
        payload_bodies = list(plant.GetBodyIndices(
            plant.GetModelInstanceByName(driver.end_effector_model)))
    if payload_bodies:
        payload = plant.CalcSpatialInertia(context, flange.body_frame(),
                                           payload_bodies)
    else:
        payload = SpatialInertia.Zero()
    scoped = ScopedName.Parse(driver.tcp_frame)
    if plant.HasModelInstanceNamed(scoped.get_namespace()):
        tcp = plant.GetFrameByName(
            scoped.get_element(),
            plant.GetModelInstanceByName(scoped.get_namespace()))
        X_FlangeTcp = plant.CalcRelativeTransform(context, flange.body_frame(),
                                                  tcp)
    else:
        X_FlangeTcp = RigidTransform()
    arm_file = _arm_model_file(scenario)
    return make_arm_control_model(
        arm_model_file=arm_file,
        X_W0=plant.EvalBodyPoseInWorld(context, base),
        payload_inertia_about_flange=payload, X_FlangeTcp=X_FlangeTcp)


def _arm_model_file(scenario: Scenario) -> str:
    package_map = configure_parser(Parser(MultibodyPlant(0.0))).package_map()
    flat = FlattenModelDirectives(
        ModelDirectives(directives=scenario.directives), package_map)
    for directive in flat.directives:
        if (directive.add_model is not None
                and directive.add_model.name == scenario.arm_model):
            return directive.add_model.file
    raise ScenarioError(f"no add_model directive names the arm model "
                        f"'{scenario.arm_model}'")
