"""Collision-free joint-space transit of the arm: the motion source's planner.

Each piece is a plain function, so tests (and other callers) can use it
without a diagram:

  - TransitCollisionModel / make_transit_collision_model: the motion
    source's own collision world. It is a separate plant parsed from the
    scenario's model files (never the simulator's plant or its state). The
    robot is the arm plus its gripper; the environment is the static scene
    (the bodies welded to the world) plus obstacle boxes that a caller, e.g.
    perception, reports. Free bodies such as blocks are not obstacles: their
    poses in the directives are where they started, not where they are.
  - solve_collision_free_ik: full IK of a TCP pose from several seeds,
    keeping only solutions that the collision checker accepts.
  - plan_joint_path: OMPL RRTConnect against Drake's
    SceneGraphCollisionChecker (its edge test is OMPL's motion validator).
  - shortcut_path: greedy pruning then random shortcuts, each new edge
    checked with the same edge test.
  - time_parameterize_path: rest-to-rest minimum-jerk segments within the
    FR3's joint velocity, acceleration and jerk limits.
  - plan_transit_to_configuration / plan_transit: all of it, from a
    measured configuration to a goal configuration or a TCP pose.

Why rest-to-rest minimum-jerk segments rather than TOPP-RA: the shortcut
path is piecewise linear in joint space, and only those straight edges were
collision checked. Moving along each edge with the quintic time scaling
s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 keeps the arm exactly on the checked
edges; its peaks are closed-form (speed 1.875 L/T, acceleration 5.77 L/T^2,
jerk 60 L/T^3 for an edge of length L traversed in T), so each limit holds
by construction and a test can check it; the acceleration is continuous
(the impedance controller feeds it forward) and nothing can fail to
converge. TOPP-RA would be faster through the corners, but only on a path
smoothed through them, which leaves the checked edges. The price is a stop
at each corner; after shortcutting there are few.
"""

import contextlib
import dataclasses as dc
import logging
import time

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou
from pydrake.common import Parallelism
from pydrake.geometry import Box
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import ModelDirectives, ProcessModelDirectives
from pydrake.multibody.tree import BodyIndex, ScopedName
from pydrake.planning import RobotDiagramBuilder, SceneGraphCollisionChecker
from pydrake.solvers import Solve

from novaplan_drake.controllers import ArmControlModel
from novaplan_drake.gripper import finger_position_for_opening
from novaplan_drake.resources import configure_parser
from novaplan_drake.scenario import (
    FR3_Q_READY,
    GripperDriver,
    JointImpedanceDriver,
    Scenario,
    ScenarioError,
)

# OMPL logs "Info:" lines to stdout by default (drake-notes gotcha 4).
ou.setLogLevel(ou.LogLevel.LOG_WARN)

# FR3 joint limits that the URDF does not carry (hardware.md section 2,
# Franka's FCI documentation; the same for every joint).
FR3_MAX_JOINT_ACCELERATION = 10.0  # rad/s^2
FR3_MAX_JOINT_JERK = 5000.0  # rad/s^3

# The peaks of the minimum-jerk time scaling s(tau) on tau in [0, 1]:
# max s' = 15/8, max |s''| = 10/sqrt(3), max |s'''| = 60 (at tau = 0, 1).
_PEAK_SPEED = 1.875
_PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)
_PEAK_JERK = 60.0

# The wrist links the gripper is bolted to, and the base links that touch
# the surface the arm stands on: the station filters the same pairs
# (station.py), so the two collision worlds agree.
_WRIST_BODY_NAMES = ("fr3_link6", "fr3_link7", "fr3_link8")
_MOUNT_BODY_NAMES = ("fr3_link0", "fr3_link1")

# Names of the groups of shapes added to the checker after it is built.
_OBSTACLE_GROUP = "obstacle_boxes"
_HELD_OBJECT_GROUP = "held_object"


class FailureKind:
    """The cause of a failed motion, as the first words of its reason."""

    REJECTED = "rejected"
    IK = "IK failure"
    PLANNING = "transit planning failed"
    COLLISION = "collision on path"
    JOINT_LIMIT = "joint limit"
    LIMIT = "limit"
    TIMEOUT = "timeout"
    TRACKING = "tracking failure"


@dc.dataclass(frozen=True)
class ObstacleBox:
    """A box the arm must avoid, e.g. one that perception reports."""

    name: str
    size: tuple  # full side lengths along the box's x, y, z, m
    X_WB: RigidTransform  # the box's centre and axes in the world


@dc.dataclass(frozen=True)
class HeldObjectBox:
    """A box held in the gripper, which moves with it."""

    size: tuple  # full side lengths, m
    X_EO: RigidTransform  # the box's centre in the TCP frame E


@dc.dataclass
class TransitConfig:
    """Settings of the transit planner."""

    # Seeds OMPL's random numbers and the IK seeds: the same inputs give
    # the same path.
    seed: int = 0
    # RRTConnect's wall-time budget, s.
    planning_timeout: float = 2.0
    # Distance kept between the robot and the static scene, m. Relaxed to
    # zero when the start or the goal is closer than this (an arm that
    # just placed something is near the table).
    padding: float = 0.01
    # Step of the checker's edge test, rad.
    edge_step_size: float = 0.05
    # IK goals keep this far from the joint position limits (the
    # differential IK that follows needs room), rad.
    joint_limit_margin: float = 0.02
    # Seeds tried for the goal's IK: the start, the nominal posture, then
    # random ones.
    num_ik_seeds: int = 12
    ik_position_tolerance: float = 2e-4  # m
    ik_rotation_tolerance: float = np.deg2rad(0.2)  # rad
    # Random shortcut attempts after the greedy pruning.
    shortcut_iterations: int = 60
    # Fractions of the FR3's joint limits the transit may use.
    velocity_fraction: float = 0.5
    acceleration_fraction: float = 0.5
    jerk_fraction: float = 0.5
    # The TCP's angular speed is at most the sum of the joint speeds (each
    # joint adds its own axis' rotation): the timing keeps that sum within
    # this (rad/s; the safety filter refuses a TCP above 2.5 rad/s, and
    # joint-wise limits alone let a wrist turn reach that).
    max_tcp_angular_speed: float = 2.0
    # The shortest segment duration, s (keeps tiny edges well-posed).
    min_segment_duration: float = 0.05
    # The posture tried as the second IK seed.
    nominal_positions: list[float] = dc.field(
        default_factory=lambda: list(FR3_Q_READY))


def _quiet_drake_info():
    """Silences Drake's INFO lines (the checker's context allocation)."""
    logger = logging.getLogger("drake")

    @contextlib.contextmanager
    def quiet():
        level = logger.level
        logger.setLevel(logging.WARNING)
        try:
            yield
        finally:
            logger.setLevel(level)

    return quiet()


class TransitCollisionModel:
    """The motion source's collision world and the names it needs.

    Configurations passed to the methods are the arm's n joint positions
    plus, where it matters, the gripper opening (m between the pads); the
    full plant configuration (gripper fingers, free bodies at their
    directive poses) is filled in here.
    """

    def __init__(self, *, robot_diagram, checker: SceneGraphCollisionChecker,
                 arm, gripper, tcp_frame_name: str,
                 gripper_finger_joint_names: tuple = (),
                 gripper_max_opening: float = 0.085,
                 padding: float = 0.01):
        self.robot_diagram = robot_diagram
        self.checker = checker
        self.plant = robot_diagram.plant()
        self.arm = arm
        self.gripper = gripper
        plant = self.plant
        self._plant_context = plant.CreateDefaultContext()
        self._q_nominal = plant.GetPositions(self._plant_context)
        self.arm_joint_names = []
        arm_indices = []
        for index in plant.GetJointIndices(arm):
            joint = plant.get_joint(index)
            if joint.num_positions() == 1:
                self.arm_joint_names.append(joint.name())
                arm_indices.append(joint.position_start())
        self._arm_indices = np.array(arm_indices)
        self._finger_indices = np.array([
            plant.GetJointByName(name, gripper).position_start()
            for name in gripper_finger_joint_names], dtype=int)
        self.gripper_max_opening = gripper_max_opening
        scoped = ScopedName.Parse(tcp_frame_name)
        self._tcp_frame = plant.GetFrameByName(
            scoped.get_element(),
            plant.GetModelInstanceByName(scoped.get_namespace()))
        self._padding = padding
        self.obstacle_boxes = ()
        self.held_object = None

    # ----- configurations -----

    @property
    def num_arm_joints(self) -> int:
        return len(self._arm_indices)

    def arm_position_limits(self):
        """(lower, upper) of the arm's joints, from the model file."""
        return (self.plant.GetPositionLowerLimits()[self._arm_indices],
                self.plant.GetPositionUpperLimits()[self._arm_indices])

    def full_configuration(self, q_arm, gripper_opening=None) -> np.ndarray:
        """The checker's plant configuration for arm joints + opening."""
        q = self._q_nominal.copy()
        q[self._arm_indices] = q_arm
        if self._finger_indices.size:
            opening = (self.gripper_max_opening if gripper_opening is None
                       else gripper_opening)
            q[self._finger_indices] = finger_position_for_opening(
                opening, self.gripper_max_opening)
        return q

    def tcp_pose(self, q_arm, gripper_opening=None) -> RigidTransform:
        """X_WE of the TCP in this model (for consistency checks)."""
        self.plant.SetPositions(self._plant_context,
                                self.full_configuration(q_arm,
                                                        gripper_opening))
        return self._tcp_frame.CalcPoseInWorld(self._plant_context)

    # ----- collision queries -----

    @property
    def padding(self) -> float:
        return self._padding

    @contextlib.contextmanager
    def padding_as(self, padding: float):
        """Temporarily keeps `padding` (m) from the environment."""
        previous = self._padding
        self.checker.SetPaddingAllRobotEnvironmentPairs(padding)
        self._padding = padding
        try:
            yield
        finally:
            self.checker.SetPaddingAllRobotEnvironmentPairs(previous)
            self._padding = previous

    def is_collision_free(self, q_arm, gripper_opening=None) -> bool:
        return bool(self.checker.CheckConfigCollisionFree(
            self.full_configuration(q_arm, gripper_opening)))

    def is_edge_collision_free(self, q_a, q_b, gripper_opening=None) -> bool:
        """The straight joint-space edge, checked every edge_step_size."""
        return bool(self.checker.CheckEdgeCollisionFree(
            self.full_configuration(q_a, gripper_opening),
            self.full_configuration(q_b, gripper_opening)))

    def colliding_pairs(self, q_arm, gripper_opening=None) -> tuple:
        """The (robot body, other body) names in collision at a
        configuration (with the current padding), in the checker's order."""
        clearance = self.checker.CalcRobotClearance(
            self.full_configuration(q_arm, gripper_opening),
            max(self._padding, 0.0) + 0.01)
        pairs = []
        for robot, other, distance in zip(clearance.robot_indices(),
                                          clearance.other_indices(),
                                          clearance.distances()):
            if distance > 0.0:
                continue
            names = (self._body_label(robot), self._body_label(other))
            if names not in pairs:
                pairs.append(names)
        return tuple(pairs)

    def describe_collisions(self, q_arm, gripper_opening=None,
                            limit: int = 3) -> str:
        """The colliding body pairs at a configuration, for messages."""
        pairs = self.colliding_pairs(q_arm, gripper_opening)
        if not pairs:
            return "no colliding pair found"
        text = ", ".join(f"{a} with {b}" for a, b in pairs[:limit])
        if len(pairs) > limit:
            text += f" (+{len(pairs) - limit} more)"
        return text

    def _body_label(self, body_index) -> str:
        body = self.plant.get_body(body_index)
        if body.index() == self.plant.world_body().index():
            # Only added obstacle boxes hang on the world body.
            return "an obstacle box"
        return body.name()

    # ----- what perception and grasping add -----

    def set_obstacle_boxes(self, boxes) -> None:
        """Replaces the extra obstacle boxes (e.g. from perception)."""
        self.checker.RemoveAllAddedCollisionShapes(_OBSTACLE_GROUP)
        world = self.plant.world_body()
        for box in boxes:
            self.checker.AddCollisionShapeToBody(
                _OBSTACLE_GROUP, world, Box(*box.size), box.X_WB)
        self.obstacle_boxes = tuple(boxes)

    def set_held_object(self, held: HeldObjectBox | None) -> None:
        """Treats a held object as part of the gripper (None releases).

        The box hangs on the body that carries the TCP frame; collisions
        with the fingers and the wrist are filtered as theirs are.
        """
        self.checker.RemoveAllAddedCollisionShapes(_HELD_OBJECT_GROUP)
        self.held_object = held
        if held is None:
            return
        body = self._tcp_frame.body()
        X_BodyE = self._tcp_frame.GetFixedPoseInBodyFrame()
        self.checker.AddCollisionShapeToBody(
            _HELD_OBJECT_GROUP, body, Box(*held.size), X_BodyE @ held.X_EO)


def make_transit_collision_model(
        scenario: Scenario, *, padding: float = 0.01,
        edge_step_size: float = 0.05,
        obstacle_boxes=()) -> TransitCollisionModel:
    """Builds the collision world from the scenario's model directives.

    The plant is parsed anew from the model files the directives name, so
    nothing here reads the simulator. The robot is `scenario.arm_model` and
    the gripper (the GripperDriver's model, else the JointImpedanceDriver's
    end effector); every body not welded to the world is ignored.
    """
    robot_builder = RobotDiagramBuilder(time_step=0.0)
    parser = configure_parser(robot_builder.parser())
    try:
        ProcessModelDirectives(
            directives=ModelDirectives(directives=scenario.directives),
            parser=parser)
    except Exception as error:  # Drake raises RuntimeError / ValueError.
        raise ScenarioError(f"Cannot process the scenario's model "
                            f"directives for the collision model: "
                            f"{error}") from error
    plant = robot_builder.plant()
    plant.Finalize()
    robot_diagram = robot_builder.Build()

    if not plant.HasModelInstanceNamed(scenario.arm_model):
        raise ScenarioError(f"arm_model '{scenario.arm_model}' is not a "
                            f"model the directives add")
    arm = plant.GetModelInstanceByName(scenario.arm_model)
    impedance = next((driver for driver in scenario.model_drivers.values()
                      if isinstance(driver, JointImpedanceDriver)),
                     JointImpedanceDriver())
    gripper_name, gripper_driver = next(
        ((name, driver) for name, driver in scenario.model_drivers.items()
         if isinstance(driver, GripperDriver)), (None, None))
    gripper_name = gripper_name or impedance.end_effector_model
    if not plant.HasModelInstanceNamed(gripper_name):
        raise ScenarioError(f"the gripper model '{gripper_name}' is not a "
                            f"model the directives add")
    gripper = plant.GetModelInstanceByName(gripper_name)
    finger_joints = ()
    max_opening = 0.085
    if gripper_driver is not None:
        finger_joints = (gripper_driver.actuated_joint,
                         gripper_driver.coupled_joint)
        max_opening = gripper_driver.max_opening

    with _quiet_drake_info():
        checker = SceneGraphCollisionChecker(
            model=robot_diagram, robot_model_instances=[arm, gripper],
            edge_step_size=edge_step_size, env_collision_padding=padding,
            # One thread: the results must not depend on the machine, and
            # the other stages share the cores.
            implicit_context_parallelism=Parallelism(False))

    # The same filters as the station's.
    def bodies(model_instance):
        return [plant.get_body(index)
                for index in plant.GetBodyIndices(model_instance)]

    for gripper_body in bodies(gripper):
        for name in _WRIST_BODY_NAMES:
            if plant.HasBodyNamed(name, arm):
                checker.SetCollisionFilteredBetween(
                    gripper_body.index(),
                    plant.GetBodyByName(name, arm).index(), True)
    if (scenario.arm_mount_model
            and plant.HasModelInstanceNamed(scenario.arm_mount_model)):
        mount = plant.GetModelInstanceByName(scenario.arm_mount_model)
        for mount_body in bodies(mount):
            for name in _MOUNT_BODY_NAMES:
                if plant.HasBodyNamed(name, arm):
                    checker.SetCollisionFilteredBetween(
                        mount_body.index(),
                        plant.GetBodyByName(name, arm).index(), True)

    # Free bodies are not obstacles: where they are now is perception's
    # business, not the directives'.
    static = {body.index() for body in plant.GetBodiesWeldedTo(
        plant.world_body())}
    all_bodies = [plant.get_body(BodyIndex(i))
                  for i in range(plant.num_bodies())]
    robot_bodies = [body for body in all_bodies
                    if checker.IsPartOfRobot(body)]
    for body in all_bodies:
        if body.index() in static or checker.IsPartOfRobot(body):
            continue
        for robot_body in robot_bodies:
            checker.SetCollisionFilteredBetween(robot_body.index(),
                                                body.index(), True)

    model = TransitCollisionModel(
        robot_diagram=robot_diagram, checker=checker, arm=arm,
        gripper=gripper, tcp_frame_name=impedance.tcp_frame,
        gripper_finger_joint_names=finger_joints,
        gripper_max_opening=max_opening, padding=padding)
    model.set_obstacle_boxes(obstacle_boxes)
    return model


# ----- inverse kinematics -----


@dc.dataclass(frozen=True)
class IkSolution:
    """A collision-free IK solution, or why there is none."""

    q: np.ndarray | None
    reason: str = ""
    num_seeds: int = 0
    num_reached: int = 0  # seeds whose IK converged (collision-free or not)
    seconds: float = 0.0

    @property
    def success(self) -> bool:
        return self.q is not None


def solve_pose_ik_within_limits(model: ArmControlModel, X_WE: RigidTransform,
                                q_guess, lower, upper,
                                position_tolerance: float = 2e-4,
                                rotation_tolerance: float = np.deg2rad(0.2)):
    """Full IK of one TCP pose with the joints inside [lower, upper].

    As diff_ik_source.solve_pose_ik, but with caller-given (tightened)
    joint bounds, so the solution leaves the differential IK room to move.
    Returns the joint positions, or None when the pose is out of reach.
    """
    plant = model.plant
    ik = InverseKinematics(plant, with_joint_limits=False)
    frame = model.tcp_frame()
    p = X_WE.translation()
    ik.AddPositionConstraint(frame, np.zeros(3), plant.world_frame(),
                             p - position_tolerance, p + position_tolerance)
    ik.AddOrientationConstraint(frame, RotationMatrix(), plant.world_frame(),
                                X_WE.rotation(), rotation_tolerance)
    program = ik.get_mutable_prog()
    q = ik.q()
    program.AddBoundingBoxConstraint(lower, upper, q)
    q_guess = np.clip(q_guess, lower, upper)
    program.AddQuadraticErrorCost(np.eye(len(q_guess)), q_guess, q)
    program.SetInitialGuess(q, q_guess)
    result = Solve(program)
    if not result.is_success():
        return None
    return result.GetSolution(q)


def solve_collision_free_ik(arm_model: ArmControlModel,
                            collision_model: TransitCollisionModel,
                            X_WE: RigidTransform, q_start,
                            gripper_opening: float | None,
                            config: TransitConfig = TransitConfig(),
                            what: str = "the first pose") -> IkSolution:
    """IK of a TCP pose that the collision checker accepts.

    Seeds: `q_start` (so the nearest solution wins), the nominal posture,
    then random postures drawn from `config.seed`. The collision test uses
    the model's current padding.
    """
    started = time.perf_counter()
    lower, upper = arm_model.position_limits()
    margin = config.joint_limit_margin
    lower, upper = lower + margin, upper - margin
    generator = np.random.default_rng(config.seed)
    seeds = [np.asarray(q_start, dtype=float),
             np.asarray(config.nominal_positions, dtype=float)]
    while len(seeds) < config.num_ik_seeds:
        seeds.append(generator.uniform(lower, upper))
    seeds = seeds[:max(config.num_ik_seeds, 1)]
    num_reached = 0
    last_collision = ""
    for seed in seeds:
        q = solve_pose_ik_within_limits(
            arm_model, X_WE, seed, lower, upper,
            config.ik_position_tolerance, config.ik_rotation_tolerance)
        if q is None:
            continue
        num_reached += 1
        if collision_model.is_collision_free(q, gripper_opening):
            return IkSolution(q=q, num_seeds=len(seeds),
                              num_reached=num_reached,
                              seconds=time.perf_counter() - started)
        last_collision = collision_model.describe_collisions(
            q, gripper_opening)
    p = np.round(X_WE.translation(), 3).tolist()
    if num_reached == 0:
        detail = (f"unreachable within the joint limits from "
                  f"{len(seeds)} seeds")
    else:
        detail = (f"{num_reached} of {len(seeds)} seeds reached it, all in "
                  f"collision ({last_collision})")
    return IkSolution(
        q=None, num_seeds=len(seeds), num_reached=num_reached,
        seconds=time.perf_counter() - started,
        reason=(f"{FailureKind.IK}: no collision-free configuration for "
                f"{what} (TCP at {p} m): {detail}"))


# ----- paths -----


def path_length(waypoints) -> float:
    """The Euclidean joint-space length of a piecewise-linear path, rad."""
    waypoints = np.asarray(waypoints, dtype=float)
    if len(waypoints) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)))


class _EdgeValidator(ob.MotionValidator):
    """OMPL's motion test = the Drake checker's edge test.

    So the planner and the final validation agree on what a free edge is.
    """

    def __init__(self, space_information, is_edge_free, num_joints):
        super().__init__(space_information)
        self._is_edge_free = is_edge_free
        self._num_joints = num_joints
        self.num_checks = 0

    def checkMotion(self, *args):
        self.num_checks += 1
        n = self._num_joints
        q_a = np.fromiter((args[0][i] for i in range(n)), float, n)
        q_b = np.fromiter((args[1][i] for i in range(n)), float, n)
        # N.B. OMPL needs a Python bool (drake-notes gotcha 4).
        return bool(self._is_edge_free(q_a, q_b))


@dc.dataclass(frozen=True)
class JointPathResult:
    """A collision-free piecewise-linear joint path, or why there is none."""

    waypoints: np.ndarray | None  # K x n, from start to goal
    reason: str = ""
    seconds: float = 0.0
    used_planner: bool = False  # False when the straight edge was free
    num_edge_checks: int = 0

    @property
    def success(self) -> bool:
        return self.waypoints is not None


def _seed_ompl(seed: int) -> None:
    # OMPL derives every RNG instance's seed from one generator; setting its
    # seed before each plan restarts that sequence, so a plan depends only
    # on its inputs. (OMPL logs an error when the seed is set after sampling
    # has begun, even though the restart works: silence it here.)
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed) + 1)  # 0 is not a valid OMPL seed
    finally:
        ou.setLogLevel(ou.LogLevel.LOG_WARN)


def plan_joint_path(collision_model: TransitCollisionModel, q_start, q_goal,
                    gripper_opening: float | None, lower, upper,
                    config: TransitConfig = TransitConfig()
                    ) -> JointPathResult:
    """RRTConnect from q_start to q_goal within [lower, upper].

    Both ends must be collision-free at the model's current padding. When
    the straight edge is free it is the path, and no planner runs.
    """
    started = time.perf_counter()
    q_start = np.asarray(q_start, dtype=float)
    q_goal = np.asarray(q_goal, dtype=float)
    num_joints = q_start.size

    def is_edge_free(q_a, q_b):
        return collision_model.is_edge_collision_free(q_a, q_b,
                                                      gripper_opening)

    if is_edge_free(q_start, q_goal):
        return JointPathResult(waypoints=np.array([q_start, q_goal]),
                               seconds=time.perf_counter() - started,
                               used_planner=False, num_edge_checks=1)

    _seed_ompl(config.seed)
    space = ob.RealVectorStateSpace(num_joints)
    bounds = ob.RealVectorBounds(num_joints)
    for i in range(num_joints):
        bounds.setLow(i, float(lower[i]))
        bounds.setHigh(i, float(upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)

    def is_state_valid(state) -> bool:
        q = np.fromiter((state[i] for i in range(num_joints)), float,
                        num_joints)
        return collision_model.is_collision_free(q, gripper_opening)

    setup.setStateValidityChecker(is_state_valid)
    space_information = setup.getSpaceInformation()
    validator = _EdgeValidator(space_information, is_edge_free, num_joints)
    space_information.setMotionValidator(validator)
    start, goal = space.allocState(), space.allocState()
    for i in range(num_joints):
        start[i] = float(q_start[i])
        goal[i] = float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    setup.setPlanner(og.RRTConnect(space_information))
    setup.solve(float(config.planning_timeout))
    waypoints = None
    if setup.haveExactSolutionPath():
        path = setup.getSolutionPath()
        waypoints = np.array([
            [state[i] for i in range(num_joints)]
            for state in path.getStates()])
        del path
    num_checks = validator.num_checks
    # Drop the OMPL objects that hold Python callbacks now (nanobind warns
    # about instances still alive at exit otherwise).
    del setup, validator, space_information, start, goal, space
    seconds = time.perf_counter() - started
    if waypoints is None:
        return JointPathResult(
            waypoints=None, seconds=seconds, used_planner=True,
            num_edge_checks=num_checks,
            reason=(f"{FailureKind.PLANNING} after {seconds:.1f} s: "
                    f"RRTConnect found no collision-free path "
                    f"(budget {config.planning_timeout:.1f} s, "
                    f"{num_checks} edge checks)"))
    # The path ends exactly at the requested configurations.
    waypoints[0], waypoints[-1] = q_start, q_goal
    return JointPathResult(waypoints=waypoints, seconds=seconds,
                           used_planner=True, num_edge_checks=num_checks)


def _point_on_path(waypoints, cumulative, distance):
    index = int(np.clip(np.searchsorted(cumulative, distance, side="right")
                        - 1, 0, len(waypoints) - 2))
    length = cumulative[index + 1] - cumulative[index]
    fraction = 0.0 if length <= 0 else (distance - cumulative[index]) / length
    return index, (waypoints[index]
                   + fraction * (waypoints[index + 1] - waypoints[index]))


def _without_duplicates(waypoints, tolerance=1e-9):
    kept = [waypoints[0]]
    for q in waypoints[1:]:
        if np.linalg.norm(q - kept[-1]) > tolerance:
            kept.append(q)
    if len(kept) == 1:
        kept.append(waypoints[-1])
    return np.array(kept)


def _prune_greedily(path, is_edge_free):
    # From each kept waypoint, jump to the farthest one a free edge reaches.
    pruned, i = [path[0]], 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not is_edge_free(path[i], path[j]):
            j -= 1
        pruned.append(path[j])
        i = j
    return np.array(pruned)


def shortcut_path(collision_model: TransitCollisionModel, waypoints,
                  gripper_opening: float | None, iterations: int = 60,
                  seed: int = 0, cost=path_length) -> np.ndarray:
    """A cheaper path with the same ends, every new edge checked.

    Greedy pruning, then `iterations` random shortcuts between two points on
    different edges (kept when the edge is free and `cost` drops), then
    greedy pruning again. `cost` maps waypoints to a number: the joint-space
    length by default; the transit passes its execution time, so that a
    shortcut that adds corners (each a stop) is not taken for nothing.
    Removing a waypoint never costs more (both costs are subadditive).
    """
    path = _without_duplicates(np.asarray(waypoints, dtype=float))

    def is_edge_free(q_a, q_b):
        return collision_model.is_edge_collision_free(q_a, q_b,
                                                      gripper_opening)

    path = _prune_greedily(path, is_edge_free)
    path_cost = cost(path)
    generator = np.random.default_rng(seed)
    for _ in range(iterations):
        if len(path) < 3:
            break
        cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(
            np.diff(path, axis=0), axis=1))])
        a, b = np.sort(generator.uniform(0.0, cumulative[-1], 2))
        index_a, q_a = _point_on_path(path, cumulative, a)
        index_b, q_b = _point_on_path(path, cumulative, b)
        if index_a == index_b:
            continue
        candidate = _without_duplicates(np.vstack(
            [path[:index_a + 1], q_a, q_b, path[index_b + 1:]]))
        candidate_cost = cost(candidate)
        # Cost first: it is cheaper than the edge test.
        if (candidate_cost < path_cost - 1e-9
                and is_edge_free(q_a, q_b)):
            path, path_cost = candidate, candidate_cost
    return _prune_greedily(path, is_edge_free)


def find_colliding_edge(collision_model: TransitCollisionModel, waypoints,
                        gripper_opening: float | None) -> int:
    """The index of the first edge in collision, or -1 if all are free."""
    for index in range(len(waypoints) - 1):
        if not collision_model.is_edge_collision_free(
                waypoints[index], waypoints[index + 1], gripper_opening):
            return index
    return -1


# ----- time parameterisation -----


def minimum_jerk_scaling(tau):
    """s, ds/dtau, d2s/dtau2, d3s/dtau3 of 10 tau^3 - 15 tau^4 + 6 tau^5."""
    tau = np.clip(tau, 0.0, 1.0)
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    ddds = 60.0 - 360.0 * tau + 360.0 * tau ** 2
    return s, ds, dds, ddds


@dc.dataclass(frozen=True)
class RestToRestJointTrajectory:
    """Straight joint-space segments, each a minimum-jerk move from rest.

    `breaks[k]` is when waypoint k is reached (breaks[0] = 0). Positions
    are exactly on the straight edges between waypoints; velocity and
    acceleration are zero at every waypoint.
    """

    waypoints: np.ndarray  # K x n
    breaks: np.ndarray  # K

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    @property
    def duration(self) -> float:
        return float(self.breaks[-1])

    def _locate(self, time_s: float):
        time_s = float(np.clip(time_s, 0.0, self.duration))
        index = int(np.clip(np.searchsorted(self.breaks, time_s,
                                            side="right") - 1,
                            0, len(self.breaks) - 2))
        period = self.breaks[index + 1] - self.breaks[index]
        tau = (time_s - self.breaks[index]) / period
        delta = self.waypoints[index + 1] - self.waypoints[index]
        return index, tau, period, delta

    def position(self, time_s: float) -> np.ndarray:
        if len(self.breaks) < 2:
            return self.waypoints[0].copy()
        index, tau, _, delta = self._locate(time_s)
        return self.waypoints[index] + minimum_jerk_scaling(tau)[0] * delta

    def velocity(self, time_s: float) -> np.ndarray:
        if len(self.breaks) < 2 or not 0.0 < time_s < self.duration:
            return np.zeros(self.waypoints.shape[1])
        _, tau, period, delta = self._locate(time_s)
        return minimum_jerk_scaling(tau)[1] / period * delta

    def acceleration(self, time_s: float) -> np.ndarray:
        if len(self.breaks) < 2 or not 0.0 < time_s < self.duration:
            return np.zeros(self.waypoints.shape[1])
        _, tau, period, delta = self._locate(time_s)
        return minimum_jerk_scaling(tau)[2] / period ** 2 * delta


def time_parameterize_path(waypoints, velocity_limits, acceleration_limits,
                           jerk_limits, min_segment_duration: float = 0.05,
                           max_speed_sum: float | None = None
                           ) -> RestToRestJointTrajectory:
    """The fastest rest-to-rest minimum-jerk timing within the limits.

    Each segment takes the shortest T for which every joint's peak speed
    (1.875 |dq| / T), acceleration (5.77 |dq| / T^2) and jerk
    (60 |dq| / T^3) stay within its limit, and, with `max_speed_sum`, the
    sum of the joints' peak speeds (a bound on the TCP's angular speed)
    stays within that.
    """
    if max_speed_sum is not None and not max_speed_sum > 0:
        raise ValueError(f"time_parameterize_path: max_speed_sum (the TCP "
                         f"angular speed bound, TransitConfig."
                         f"max_tcp_angular_speed) must be > 0, got "
                         f"{max_speed_sum}")
    waypoints = np.asarray(waypoints, dtype=float)
    velocity_limits = np.asarray(velocity_limits, dtype=float)
    acceleration_limits = np.asarray(acceleration_limits, dtype=float)
    jerk_limits = np.asarray(jerk_limits, dtype=float)
    breaks = [0.0]
    for q_a, q_b in zip(waypoints[:-1], waypoints[1:]):
        delta = np.abs(q_b - q_a)
        period = max(
            min_segment_duration,
            float(np.max(_PEAK_SPEED * delta / velocity_limits)),
            float(np.max(np.sqrt(_PEAK_ACCELERATION * delta
                                 / acceleration_limits))),
            float(np.max(np.cbrt(_PEAK_JERK * delta / jerk_limits))))
        if max_speed_sum is not None:
            period = max(period, _PEAK_SPEED * float(delta.sum())
                         / max_speed_sum)
        breaks.append(breaks[-1] + period)
    return RestToRestJointTrajectory(waypoints=waypoints,
                                     breaks=np.asarray(breaks))


def transit_limits(arm_model: ArmControlModel,
                   config: TransitConfig = TransitConfig()):
    """(velocity, acceleration, jerk) limits per joint for the transit."""
    _, velocity_upper = arm_model.velocity_limits()
    num_joints = arm_model.num_joints
    return (config.velocity_fraction * np.abs(velocity_upper),
            config.acceleration_fraction * FR3_MAX_JOINT_ACCELERATION
            * np.ones(num_joints),
            config.jerk_fraction * FR3_MAX_JOINT_JERK * np.ones(num_joints))


# ----- the whole transit -----


@dc.dataclass(frozen=True)
class TransitPlan:
    """A timed collision-free transit, or the reason there is none."""

    success: bool
    reason: str = ""
    q_goal: np.ndarray | None = None
    raw_waypoints: np.ndarray | None = None  # the planner's path
    waypoints: np.ndarray | None = None  # after shortcutting
    trajectory: RestToRestJointTrajectory | None = None
    used_planner: bool = False
    padding: float = 0.0  # the clearance the path keeps, m
    timings: dict = dc.field(default_factory=dict)  # wall seconds

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    @property
    def raw_length(self) -> float:
        return (path_length(self.raw_waypoints)
                if self.raw_waypoints is not None else 0.0)

    @property
    def length(self) -> float:
        return (path_length(self.waypoints)
                if self.waypoints is not None else 0.0)


def _check_start_limits(q_start, lower, upper, joint_names,
                        tolerance: float = 0.01):
    """(q clipped into the limits, reason if it is too far outside)."""
    below = lower - q_start
    above = q_start - upper
    excess = np.maximum(below, above)
    worst = int(np.argmax(excess))
    if excess[worst] > tolerance:
        return None, (f"{FailureKind.JOINT_LIMIT}: the start configuration "
                      f"has {joint_names[worst]} = {q_start[worst]:.3f} rad, "
                      f"outside its limits [{lower[worst]:.3f}, "
                      f"{upper[worst]:.3f}]")
    return np.clip(q_start, lower, upper), ""


def plan_transit_to_configuration(
        arm_model: ArmControlModel, collision_model: TransitCollisionModel,
        q_start, q_goal, gripper_opening: float | None,
        config: TransitConfig = TransitConfig()) -> TransitPlan:
    """Plans, shortcuts, times and validates a transit from q_start to q_goal.

    The path keeps `config.padding` from the environment, relaxed to zero
    when an end is closer than that (and reported in `padding`).
    """
    timings = {}
    lower, upper = arm_model.position_limits()
    q_start, reason = _check_start_limits(
        np.asarray(q_start, dtype=float), lower, upper,
        arm_model.joint_names())
    if q_start is None:
        return TransitPlan(success=False, reason=reason, timings=timings)
    q_goal = np.asarray(q_goal, dtype=float)

    # Choose the clearance: the configured padding unless an end is closer.
    padding = config.padding
    with collision_model.padding_as(padding):
        ends_free = (collision_model.is_collision_free(q_start,
                                                       gripper_opening)
                     and collision_model.is_collision_free(q_goal,
                                                           gripper_opening))
    if not ends_free:
        padding = 0.0
    with collision_model.padding_as(padding):
        for name, q in (("start", q_start), ("goal", q_goal)):
            if not collision_model.is_collision_free(q, gripper_opening):
                pairs = collision_model.describe_collisions(q,
                                                            gripper_opening)
                return TransitPlan(
                    success=False, q_goal=q_goal, timings=timings,
                    reason=(f"{FailureKind.COLLISION}: the transit's {name} "
                            f"configuration is in collision ({pairs})"))
        path = plan_joint_path(collision_model, q_start, q_goal,
                               gripper_opening, lower, upper, config)
        timings["planning"] = path.seconds
        if not path.success:
            return TransitPlan(success=False, reason=path.reason,
                               q_goal=q_goal, used_planner=True,
                               padding=padding, timings=timings)
        started = time.perf_counter()
        limits = transit_limits(arm_model, config)

        def duration(waypoints):
            return time_parameterize_path(
                waypoints, *limits,
                min_segment_duration=config.min_segment_duration,
                max_speed_sum=config.max_tcp_angular_speed).duration

        waypoints = (shortcut_path(collision_model, path.waypoints,
                                   gripper_opening,
                                   config.shortcut_iterations, config.seed,
                                   cost=duration)
                     if path.used_planner else path.waypoints)
        timings["shortcut"] = time.perf_counter() - started
        started = time.perf_counter()
        trajectory = time_parameterize_path(
            waypoints, *limits,
            min_segment_duration=config.min_segment_duration,
            max_speed_sum=config.max_tcp_angular_speed)
        timings["parameterization"] = time.perf_counter() - started
        # The timed trajectory lies exactly on these edges: check them all
        # once more, as the last word before anything moves.
        started = time.perf_counter()
        bad_edge = find_colliding_edge(collision_model, waypoints,
                                       gripper_opening)
        timings["validation"] = time.perf_counter() - started
    if bad_edge >= 0:
        return TransitPlan(
            success=False, q_goal=q_goal, raw_waypoints=path.waypoints,
            waypoints=waypoints, used_planner=path.used_planner,
            padding=padding, timings=timings,
            reason=(f"{FailureKind.COLLISION}: transit edge {bad_edge} "
                    f"failed the final check"))
    return TransitPlan(success=True, q_goal=q_goal,
                       raw_waypoints=path.waypoints, waypoints=waypoints,
                       trajectory=trajectory,
                       used_planner=path.used_planner, padding=padding,
                       timings=timings)


def plan_transit(arm_model: ArmControlModel,
                 collision_model: TransitCollisionModel, q_start,
                 X_WE_goal: RigidTransform, gripper_opening: float | None,
                 config: TransitConfig = TransitConfig()) -> TransitPlan:
    """IK of the goal pose (collision-free), then a transit to it."""
    with collision_model.padding_as(0.0):
        ik = solve_collision_free_ik(arm_model, collision_model, X_WE_goal,
                                     q_start, gripper_opening, config)
    if not ik.success:
        return TransitPlan(success=False, reason=ik.reason,
                           timings={"ik": ik.seconds})
    plan = plan_transit_to_configuration(arm_model, collision_model,
                                         q_start, ik.q, gripper_opening,
                                         config)
    return dc.replace(plan, timings={"ik": ik.seconds, **plan.timings})
