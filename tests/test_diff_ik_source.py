"""Tests of the differential-IK trajectory source through Drake's harness.

The arm is replaced by a perfect follower: before each forced update the
measured state is set to the commanded one, so the tests isolate the IK.
"""

import dataclasses as dc
import pathlib
import unittest

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable

from arm_fixtures import make_model
from novaplan_drake.diff_ik_source import (
    ANGULAR_SPEED_CAP,
    FR3_MAX_ROTATIONAL_SPEED,
    differential_ik_step,
    DifferentialIkConfig,
    DifferentialIkTrajectorySource,
    StepCommand,
    check_trajectory_speeds,
    interpolate_pose,
    pose_error,
    solve_pose_ik,
    time_scale,
)
from novaplan_drake.scenario import FR3_Q_READY
from novaplan_drake.types import GripperSchedule, MotionStatus, PoseTrajectory


def straight_line(X_start, offset, duration, trajectory_id=1, samples=50,
                  gripper=None):
    times = np.linspace(0, duration, samples)
    poses = tuple(RigidTransform(X_start.rotation(),
                                 X_start.translation()
                                 + np.asarray(offset) * t / duration)
                  for t in times)
    return PoseTrajectory(id=trajectory_id, times=times, X_WE=poses,
                          gripper=gripper)


class TestPureFunctions(unittest.TestCase):
    def test_interpolate_pose(self):
        """Interpolation is linear in translation and slerps rotation."""
        X_a = RigidTransform([0, 0, 0])
        X_b = RigidTransform(RotationMatrix.MakeZRotation(1.0), [1, 0, 0])
        trajectory = PoseTrajectory(1, np.array([0.0, 2.0]), (X_a, X_b))
        X_mid = interpolate_pose(trajectory, 1.0)
        np.testing.assert_allclose(X_mid.translation(), [0.5, 0, 0])
        self.assertAlmostEqual(pose_error(X_a, X_mid)[1], 0.5)
        # Clamped outside the time range.
        np.testing.assert_allclose(
            interpolate_pose(trajectory, 5.0).translation(), [1, 0, 0])

    def test_speed_check(self):
        """A path faster than the FR3's 3 m/s is refused with its speed."""
        fast = straight_line(RigidTransform(), [1.0, 0, 0], 0.2)
        self.assertIn("m/s", check_trajectory_speeds(fast, 3.0, 2.5))
        slow = straight_line(RigidTransform(), [0.1, 0, 0], 1.0)
        self.assertEqual(check_trajectory_speeds(slow, 3.0, 2.5), "")


    def test_bad_slowing_settings_name_the_field(self):
        for name, value in (("min_time_scale", 0.0), ("min_time_scale", 1.5),
                            ("slow_down_error", 1.0),
                            ("max_time_behind", -1.0),
                            ("slow_down_lookahead", -0.1)):
            with self.assertRaisesRegex(ValueError, name):
                DifferentialIkConfig(**{name: value})

    def test_bad_search_settings_name_the_field(self):
        for name, value in (("search_speed", 0.0), ("search_pitch_m", -0.001),
                            ("search_turn_period", 0.0),
                            ("search_turn_rad", -0.01),
                            ("search_turn_rad", 1.0),
                            ("search_entry_time_s", 0.0),
                            ("search_max_slide_m", -0.001),
                            ("search_catch_m", 0.0),
                            ("search_catch_m", 0.004),
                            ("search_catch_hold_s", 0.0)):
            with self.assertRaisesRegex(ValueError, name):
                DifferentialIkConfig(**{name: value})

    def test_a_step_the_solver_fails_on_is_solved_slower(self):
        """A carry's step recorded on sorting seed 6: the QP reported no
        solution for it (v = 0 is feasible); differential_ik_step solves it
        for a slightly slower velocity, in the same direction, within the
        limits."""
        from pydrake.multibody.inverse_kinematics import (
            DifferentialInverseKinematicsParameters,
            DifferentialInverseKinematicsStatus,
        )
        data = np.load(pathlib.Path(__file__).parent / "data"
                       / "sorting_seed6_ik_step.npz")
        parameters = DifferentialInverseKinematicsParameters(
            num_positions=7, num_velocities=7)
        parameters.set_time_step(0.005)
        parameters.set_joint_position_limits((data["position_lower"],
                                              data["position_upper"]))
        parameters.set_joint_velocity_limits((data["velocity_lower"],
                                              data["velocity_upper"]))
        parameters.set_end_effector_translational_velocity_limits(
            [-1.0] * 3, [1.0] * 3)
        parameters.set_end_effector_angular_speed_limit(2.0)
        parameters.set_joint_centering_gain(np.eye(7))
        parameters.set_nominal_joint_position(data["q"])
        result, scale = differential_ik_step(
            data["q"], data["v_last"], data["V_WE"], data["J_WE"],
            parameters)
        self.assertEqual(result.status,
                         DifferentialInverseKinematicsStatus.kSolutionFound)
        self.assertGreaterEqual(scale, 0.5)
        v = np.array(result.joint_velocities).reshape(-1)
        self.assertTrue(np.all(np.abs(v) <= data["velocity_upper"] + 1e-6))
        V = data["J_WE"] @ v
        cosine = V @ data["V_WE"] / (np.linalg.norm(V)
                                     * np.linalg.norm(data["V_WE"]))
        self.assertGreater(cosine, 0.99)
        # Where the solver solves it as it is, no slowing.
        if scale == 1.0:
            self.skipTest("this solver solves the recorded step unscaled")

    def test_time_scale(self):
        """The path's clock runs at real time up to the slow-down lag, then
        slows linearly to min_time_scale at the lag limit."""
        config = DifferentialIkConfig(max_pose_error=0.01,
                                      max_rotation_error=0.1,
                                      slow_down_error=0.5,
                                      min_time_scale=0.1)
        self.assertEqual(time_scale(0.0, 0.0, config), 1.0)
        self.assertEqual(time_scale(0.005, 0.05, config), 1.0)
        self.assertAlmostEqual(time_scale(0.0075, 0.0, config), 0.55)
        # The worse of the two lags decides.
        self.assertAlmostEqual(time_scale(0.0, 0.075, config), 0.55)
        self.assertAlmostEqual(time_scale(0.01, 0.0, config), 0.1)
        self.assertAlmostEqual(time_scale(0.05, 1.0, config), 0.1)


class _SourceHarness:
    """Forced updates of `self.dut` on `self.context` (see the module)."""

    def _set_measured(self, q):
        self.dut.GetInputPort("robot_state").FixValue(
            self.context, np.concatenate([q, np.zeros(7)]))

    def _tracking(self):
        return self.dut.GetOutputPort("tracking").Eval(self.context)

    def _step(self, count, follow=True):
        """Forced updates at the source's period, the arm following."""
        for _ in range(count):
            if follow:
                self._set_measured(
                    self.dut.GetOutputPort("q_desired").Eval(self.context))
            scratch = self.context.Clone()
            self.dut.CalcForcedUnrestrictedUpdate(
                context=self.context, state=scratch.get_mutable_state())
            self.context.SetTimeStateAndParametersFrom(scratch)
            self.context.SetTime(self.context.get_time()
                                 + self.config.period)
            if self._tracking().status in (MotionStatus.DONE,
                                           MotionStatus.FAILED):
                return

    def _tcp(self, q):
        plant = self.model.plant
        plant_context = plant.CreateDefaultContext()
        plant.SetPositions(plant_context, q)
        return plant.CalcRelativeTransform(plant_context, plant.world_frame(),
                                           self.model.tcp_frame())


class TestDifferentialIkTrajectorySource(_SourceHarness, unittest.TestCase):
    def setUp(self, config=None):
        self.model = make_model()
        self.config = config or DifferentialIkConfig()
        self.dut = DifferentialIkTrajectorySource(self.model, self.config)
        self.context = self.dut.CreateDefaultContext()
        self.q0 = np.array(FR3_Q_READY)
        self._set_measured(self.q0)
        self.dut.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.EXECUTE)])
        self.dut.GetInputPort("trajectory").FixValue(self.context,
                                                     PoseTrajectory.empty())
        self.dut.ExecuteInitializationEvents(self.context)
        plant = self.model.plant
        plant_context = plant.CreateDefaultContext()
        plant.SetPositions(plant_context, self.q0)
        self.X_WE0 = plant.CalcRelativeTransform(
            plant_context, plant.world_frame(), self.model.tcp_frame())

    def test_initialization_holds_the_measured_posture(self):
        """After initialization the command is the measured q, status idle."""
        np.testing.assert_allclose(
            self.dut.GetOutputPort("q_desired").Eval(self.context), self.q0)
        self.assertEqual(
            self.dut.GetOutputPort("motion_status").Eval(self.context)[0],
            MotionStatus.IDLE)

    def test_hold_command_does_not_start(self):
        """With step_command HOLD a new trajectory is not started."""
        self.dut.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.HOLD)])
        self.dut.GetInputPort("trajectory").FixValue(
            self.context, straight_line(self.X_WE0, [0, 0, -0.1], 1.0))
        self._step(3)
        self.assertEqual(self._tracking().status, MotionStatus.IDLE)

    def test_tracks_a_line_to_the_end(self):
        """A 10 cm line is followed within 2 mm and ends DONE at its end."""
        schedule = GripperSchedule(np.array([0.0, 0.5]),
                                   np.array([0.085, 0.02]))
        trajectory = straight_line(self.X_WE0, [0.1, 0.05, -0.1], 1.0,
                                   gripper=schedule)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(400)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        # The command looks one IK step ahead and ramps its velocity over
        # the step, so it lags the path by about one step's travel.
        self.assertLess(tracking.peak_pose_error, 2e-3)
        q_final = self.dut.GetOutputPort("q_desired").Eval(self.context)
        translation, rotation = pose_error(self._tcp(q_final),
                                           trajectory.X_WE[-1])
        self.assertLess(translation, 1e-3)
        self.assertLess(rotation, 1e-2)
        self.assertAlmostEqual(
            self.dut.GetOutputPort("gripper_opening").Eval(self.context)[0],
            0.02)
        # A finished trajectory is not started again.
        self._step(5)
        self.assertEqual(self._tracking().status, MotionStatus.DONE)

    def test_a_start_inside_the_limit_margin_is_tracked(self):
        """A command that starts within joint_limit_margin of a position
        limit, farther in than one step at the velocity limit brings back
        (joint 1 at 2 mm from its limit), is tracked and goes no farther
        out; before, the IK had no solution at all (kNoSolutionFound)."""
        lower, upper = self.model.position_limits()
        q0 = np.array(FR3_Q_READY)
        q0[0] = upper[0] - 0.002
        velocity = self.config.joint_velocity_fraction * \
            self.model.velocity_limits()[1][0]
        self.assertGreater(self.config.joint_limit_margin - 0.002,
                           velocity * self.config.period)
        self._set_measured(q0)
        self.dut.ExecuteInitializationEvents(self.context)
        trajectory = straight_line(self._tcp(q0), [0.0, 0.0, -0.05], 1.0)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        peak = [q0[0]]
        for _ in range(400):
            self._step(1)
            peak.append(self.dut.GetOutputPort("q_desired").Eval(
                self.context)[0])
            if self._tracking().status != MotionStatus.RUNNING:
                break
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertLessEqual(max(peak), q0[0] + 1e-9)

    def test_the_commanded_turn_stays_under_the_rotational_limit(self):
        """A fast turn with a translation (2.4 rad/s about the TCP's axis
        and one across it, 0.3 m/s): at no step does the command turn the
        TCP faster than ANGULAR_SPEED_CAP of the safety filter's 2.5
        rad/s. The QP's own 2 rad/s limit let 3.6 rad/s through here, and
        2.56 on a carry (assembly seed 7, 2026-12-24), after which the
        filter held the arm."""
        self._check_the_turn_cap(ANGULAR_SPEED_CAP * FR3_MAX_ROTATIONAL_SPEED)

    def test_a_lower_filter_limit_lowers_the_turn_cap(self):
        """A scenario's filter at 1.5 rad/s (ik_config_for sets
        max_command_rotational_speed from it): the command stays under
        ANGULAR_SPEED_CAP of 1.5, not of the FR3's 2.5."""
        self.setUp(DifferentialIkConfig(max_command_rotational_speed=1.5))
        self._check_the_turn_cap(ANGULAR_SPEED_CAP * 1.5)

    def test_the_command_turn_limit_is_checked(self):
        for bad in (0.0, -1.0, FR3_MAX_ROTATIONAL_SPEED + 0.1):
            with self.assertRaisesRegex(ValueError,
                                        "max_command_rotational_speed"):
                DifferentialIkConfig(max_command_rotational_speed=bad)

    def _check_the_turn_cap(self, limit):
        duration = 0.5
        times = np.linspace(0.0, duration, 60)
        axis = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
        from pydrake.common.eigen_geometry import AngleAxis
        poses = tuple(RigidTransform(
            self.X_WE0.rotation() @ RotationMatrix(AngleAxis(
                1.2 * t / duration, axis)),
            self.X_WE0.translation() + np.array([0.15, 0.0, 0.0])
            * t / duration) for t in times)
        self.dut.GetInputPort("trajectory").FixValue(
            self.context, PoseTrajectory(id=1, times=times, X_WE=poses))
        plant = self.model.plant
        plant_context = plant.CreateDefaultContext()
        peak = 0.0
        for _ in range(300):
            self._step(1)
            tracking = self._tracking()
            plant.SetPositions(plant_context, tracking.q)
            J = plant.CalcJacobianSpatialVelocity(
                plant_context, JacobianWrtVariable.kV,
                self.model.tcp_frame(), np.zeros(3), plant.world_frame(),
                plant.world_frame())
            peak = max(peak, float(np.linalg.norm(J[:3] @ tracking.v)))
            if tracking.status != MotionStatus.RUNNING:
                break
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertGreater(peak, 0.9 * limit)  # the turn was at the limit
        self.assertLessEqual(peak, limit + 1e-9)

    def test_unreachable_pose_is_refused(self):
        """A pose 2 m away fails as unreachable before moving."""
        trajectory = straight_line(self.X_WE0, [1.5, 0, 0], 3.0)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(2)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("unreachable", tracking.reason)
        np.testing.assert_allclose(
            self.dut.GetOutputPort("q_desired").Eval(self.context), self.q0,
            atol=1e-9)

    def test_unreachable_while_moving_is_reported(self):
        """Without the up-front check, the lag past reach still fails it."""
        dut = DifferentialIkTrajectorySource(
            self.model, DifferentialIkConfig(reachability_samples=0))
        self.dut, context = dut, dut.CreateDefaultContext()
        self.context = context
        self._set_measured(self.q0)
        dut.GetInputPort("step_command").FixValue(context, [1.0])
        dut.GetInputPort("trajectory").FixValue(
            context, straight_line(self.X_WE0, [1.2, 0, 0], 3.0))
        dut.ExecuteInitializationEvents(context)
        self._step(1000)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("unreachable pose", tracking.reason)
        self.assertIn("lags the path", tracking.reason)
        # The path's clock did not slow toward poses out of reach (the
        # arm would creep on until it stood stretched out and stuck).
        self.assertLess(tracking.path_time, 3.0)
        self.assertAlmostEqual(tracking.path_time,
                               context.get_time() - tracking.start_time,
                               delta=0.011)

    def test_too_fast_trajectory_is_refused(self):
        """A path beyond the FR3's Cartesian speed limit is refused."""
        trajectory = straight_line(self.X_WE0, [0.0, 0.3, 0.0], 0.05)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(1)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("Cartesian limit", tracking.reason)

    def test_blocked_arm_fails(self):
        """If the measured joints stop following, the motion fails."""
        trajectory = straight_line(self.X_WE0, [0.0, 0.3, -0.2], 1.0)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(300, follow=False)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("does not follow", tracking.reason)

    def test_too_slow_joints_follow_the_path_slowly(self):
        """A path that needs more joint speed than the IK may use is
        followed with the path's clock slowed (to its end, the gripper on
        the path's clock), not failed as unreachable; when it falls
        further behind than max_time_behind, it fails and says so."""
        slow = dc.replace(self.config, joint_velocity_fraction=0.05)
        schedule = GripperSchedule(np.array([0.0, 0.5, 1.0]),
                                   np.array([0.085, 0.085, 0.02]))
        trajectory = straight_line(self.X_WE0, [0.0, 0.15, 0.0], 1.0,
                                   gripper=schedule)
        self.setUp(slow)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(100)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.RUNNING)
        # At 0.5 s of real time the path's clock is well behind it, and the
        # gripper has not started closing (it closes after 0.5 s of path).
        self.assertLess(tracking.path_time, 0.4)
        self.assertAlmostEqual(tracking.gripper_opening, 0.085)
        self._step(2000)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertGreater(self.context.get_time(), 1.3)
        self.assertLess(tracking.peak_pose_error,
                        self.config.max_pose_error)
        translation, _ = pose_error(self._tcp(tracking.q),
                                    trajectory.X_WE[-1])
        self.assertLess(translation, 1e-3)
        self.assertAlmostEqual(tracking.gripper_opening, 0.02)

        # With the clock at real time, the same path lags and fails.
        self.setUp(dc.replace(slow, min_time_scale=1.0))
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(2000)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("lags the path", tracking.reason)

        self.setUp(dc.replace(slow, max_time_behind=0.2))
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(2000)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("behind its schedule", tracking.reason)
        self.assertIn("unreachable", tracking.reason)

    def test_q_desired_interpolates_between_updates(self):
        """Between IK steps the velocity ramps and q_desired follows it."""
        trajectory = straight_line(self.X_WE0, [0.0, 0.0, -0.1], 1.0)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        self._step(20)
        tracking = self._tracking()
        period = self.config.period
        self.context.SetTime(tracking.sample_time + 0.5 * period)
        q_mid = self.dut.GetOutputPort("q_desired").Eval(self.context)
        v_mid = self.dut.GetOutputPort("v_desired").Eval(self.context)
        a_mid = self.dut.GetOutputPort("a_desired").Eval(self.context)
        a = (tracking.v - tracking.v_previous) / period
        np.testing.assert_allclose(a_mid, a)
        np.testing.assert_allclose(v_mid, tracking.v_previous + 0.5 * period
                                   * a)
        np.testing.assert_allclose(
            q_mid, tracking.q + tracking.v_previous * 0.5 * period
            + 0.5 * a * (0.5 * period) ** 2)


class TestRecordedCarry(_SourceHarness, unittest.TestCase):
    """A grounded track from the benchmark (hang_mug seed 7, 2026-12-21):
    a carry at up to 0.34 m/s that starts with joint 2 near zero, where
    joints 1 and 3 almost align. The command once lagged it by 23 mm at
    0.2 m/s and the motion failed: the null space pulled toward the
    current posture (no pull at all) and the elbow drifted while the TCP
    held still. Pulled toward the posture the track started from, it is
    followed closely and the elbow stays put."""

    def test_carry_near_the_shoulder_singularity(self):
        from novaplan_drake.station import MakeArmControlModel, MakeStation
        from novaplan_drake.tasks.base import get_task
        scenario = get_task("hang_mug").load_scenario()
        model = MakeArmControlModel(scenario, MakeStation(scenario))
        data = np.load(pathlib.Path(__file__).parent / "data"
                       / "hang_mug_seed7_carry.npz")
        trajectory = PoseTrajectory(
            id=1, times=data["times"],
            X_WE=tuple(RigidTransform(X) for X in data["X_WE"]))
        q_start = solve_pose_ik(model, trajectory.X_WE[0],
                                np.array(FR3_Q_READY))
        self.assertLess(abs(q_start[1]), 0.25)  # near the singularity
        self.model = model
        self.config = DifferentialIkConfig()
        self.dut = DifferentialIkTrajectorySource(model, self.config)
        self.context = self.dut.CreateDefaultContext()
        self._set_measured(q_start)
        self.dut.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.EXECUTE)])
        self.dut.GetInputPort("trajectory").FixValue(self.context,
                                                     trajectory)
        self.dut.ExecuteInitializationEvents(self.context)
        self._step(4000)
        tracking = self._tracking()
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertLess(tracking.peak_pose_error, 5e-3)
        # On time: no slowing was needed.
        self.assertLess(self.context.get_time(),
                        trajectory.duration + 0.5)
        # The elbow stayed on its side: joint 1 turned less than 0.5 rad.
        self.assertLess(abs(tracking.q[0] - q_start[0]), 0.5)


if __name__ == "__main__":
    unittest.main()


def _turn_from(X_a: RigidTransform, X_b: RigidTransform) -> float:
    """The turn about the world's vertical from X_a's rotation to X_b's."""
    R = (X_b.rotation() @ X_a.rotation().inverse()).matrix()
    return float(np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]))


class TestSearchByTouch(_SourceHarness, unittest.TestCase):
    """The search for a tight opening by touch. The arm follows the command
    except that its TCP rests on a rim 10 mm below the start until the
    command comes within `capture` of the opening's axis (a peg over a hole
    with 0.75 mm clearance whose camera fit put it 1.4 mm off); from then
    on it follows freely (in)."""

    rim_drop = 0.010
    capture = 0.0005
    setUp = TestDifferentialIkTrajectorySource.setUp

    def _run_into(self, hole_offset, search_window=(0.0, 2.0), steps=2400,
                  hole_turn=None, capture_turn=np.radians(1.0),
                  press_push=(0.0, 0.0), slide_speed=0.0,
                  mouth_radius=0.0, mouth_drop=0.0012, mouth_dwell=0.45):
        """Runs the descent over the opening `hole_offset` (m) off the start
        and, where `hole_turn` (rad) is given, turned that far about the
        vertical: then it goes in only within `capture_turn` of that turn
        too (a square peg over a square hole). While the command presses
        more than 1.75 mm into the rim, the measured TCP is pushed
        `press_push` (m) sideways off the command (the joint impedance,
        pressed, moved the TCP 1.6 mm on assembly seed 0). While it presses
        so, the rim sinks `slide_speed` (m/s) under the TCP: the held object
        slides up between the pads (a hexagonal peg 16 mm over 3 s,
        assembly seed 4). Within `mouth_radius` of the opening's axis the
        rim is `mouth_drop` lower (its chamfer, where the object is
        caught), and pressed there for `mouth_dwell` s on end the object
        goes in."""
        X_start = RigidTransform(RotationMatrix.MakeXRotation(np.pi),
                                 self.X_WE0.translation())
        q_start = solve_pose_ik(self.model, X_start, self.q0)
        self._set_measured(q_start)
        self.dut.ExecuteInitializationEvents(self.context)
        descent = straight_line(X_start, [0.0, 0.0, -0.03], 2.0)
        schedule = GripperSchedule(np.array([0.0, 2.0]),
                                   np.array([0.0, 0.085]))
        trajectory = PoseTrajectory(
            id=1, times=descent.times, X_WE=descent.X_WE, gripper=schedule,
            search_window=search_window)
        self.dut.GetInputPort("trajectory").FixValue(self.context, trajectory)
        rim_z = X_start.translation()[2] - self.rim_drop
        hole_xy = X_start.translation()[:2] + np.asarray(hole_offset)
        plant = self.model.plant
        plant_context = plant.CreateDefaultContext()
        inside, openings_while_searching = False, []
        in_mouth_for = 0.0
        # The largest change of the commanded TCP pose over one step.
        self.peak_step_translation = self.peak_step_rotation = 0.0
        X_previous = None
        for _ in range(steps):
            q = self.dut.GetOutputPort("q_desired").Eval(self.context)
            X = self._tcp(q)
            p = X.translation()
            if X_previous is not None and self._tracking().search_phase:
                translation, rotation = pose_error(X_previous, X)
                self.peak_step_translation = max(self.peak_step_translation,
                                                 translation)
                self.peak_step_rotation = max(self.peak_step_rotation,
                                              rotation)
            X_previous = X
            # Where the TCP would be, resting on the rim.
            pressed = rim_z - p[2] > 0.00175
            push = np.asarray(press_push) if pressed else np.zeros(2)
            if pressed and not inside:
                rim_z -= slide_speed * self.config.period
            inside = inside or (p[2] <= rim_z and np.linalg.norm(
                p[:2] + push - hole_xy) <= self.capture and (
                    hole_turn is None or abs(_turn_from(X_start, X)
                                             - hole_turn) <= capture_turn))
            in_mouth = not inside and np.linalg.norm(
                p[:2] + push - hole_xy) <= mouth_radius
            in_mouth_for = (in_mouth_for + self.config.period
                            if in_mouth and pressed else 0.0)
            inside = inside or in_mouth_for >= mouth_dwell
            rest_z = rim_z - (mouth_drop if in_mouth else 0.0)
            if not inside and p[2] < rest_z:
                # Resting on the rim: the measured TCP is lifted onto it
                # (and pushed aside while pressed).
                plant.SetPositions(plant_context, q)
                J = plant.CalcJacobianTranslationalVelocity(
                    plant_context, JacobianWrtVariable.kQDot,
                    self.model.tcp_frame(), np.zeros(3), plant.world_frame(),
                    plant.world_frame())
                q = q + np.linalg.pinv(J) @ np.array([push[0], push[1],
                                                      rest_z - p[2]])
            self._set_measured(q)
            self._step(1, follow=False)
            tracking = self._tracking()
            if tracking.search_phase == "searching":
                openings_while_searching.append(
                    self.dut.GetOutputPort("gripper_opening").Eval(
                        self.context)[0])
            if tracking.status in (MotionStatus.DONE, MotionStatus.FAILED):
                break
        return X_start, self._tracking(), inside, openings_while_searching

    def test_a_stalled_descent_finds_the_opening_and_keeps_its_offset(self):
        from novaplan_drake.diff_ik_source import search_report
        X_start, tracking, inside, openings = self._run_into(
            [0.0012, -0.0008])
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertTrue(inside)
        self.assertEqual(tracking.search_phase, "entered")
        np.testing.assert_allclose(tracking.search_offset[:2],
                                   [0.0012, -0.0008], atol=self.capture)
        # The gripper stayed closed while it searched (the release waits).
        self.assertTrue(openings)
        self.assertEqual(max(openings), 0.0)
        # The rest of the descent kept the offset, to the path's depth.
        p_final = self._tcp(tracking.q).translation()
        np.testing.assert_allclose(
            p_final[:2] - X_start.translation()[:2], tracking.search_offset[:2],
            atol=1e-3)
        self.assertAlmostEqual(p_final[2], X_start.translation()[2] - 0.03,
                               delta=1e-3)
        self.assertIn("went in", search_report(tracking))
        # It searched (the clock held) for as long as the spiral took to
        # reach the opening at the search's speed, give or take a turn.
        self.assertGreater(tracking.search_seconds, 0.3)
        self.assertGreaterEqual(tracking.search_skipped, 0.0)

    def test_an_opening_beyond_the_spiral_is_given_up(self):
        from novaplan_drake.diff_ik_source import search_report
        _, tracking, inside, _ = self._run_into([0.004, 0.0], steps=4000)
        self.assertFalse(inside)
        self.assertEqual(tracking.search_phase, "given up")
        self.assertLessEqual(np.linalg.norm(tracking.search_moved),
                             self.config.search_max_radius_m + 3e-4)
        self.assertIn("given up", search_report(tracking))
        # The path went on from the search's last command: no step of the
        # command after it jumped (the safety filter refuses 2.5 rad/s).
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertLess(self.peak_step_rotation / self.config.period, 2.5)
        self.assertLess(self.peak_step_translation / self.config.period,
                        0.1)

    def test_a_slide_in_the_fingers_is_not_read_as_in(self):
        from novaplan_drake.diff_ik_source import search_report
        # No opening within the spiral; the rim sinks 5 mm/s while pressed
        # (3 mm in 0.6 s: a slide, not a fall).
        _, tracking, inside, _ = self._run_into([0.004, 0.0],
                                                slide_speed=0.005,
                                                steps=4000)
        self.assertFalse(inside)
        self.assertNotEqual(tracking.search_phase, "entered")
        self.assertEqual(tracking.status, MotionStatus.FAILED)
        self.assertIn("slid in the fingers", tracking.reason)
        self.assertGreater(tracking.search_slid,
                           self.config.search_max_slide_m)
        self.assertIn("sank", search_report(tracking))

    def test_an_opening_found_while_sliding_is_still_entered(self):
        # The opening 1.5 mm off; the rim sinks 4 mm/s while pressed: the
        # stall moves down with it, and the fall into the opening reads as
        # in.
        X_start, tracking, inside, _ = self._run_into(
            [0.0015, 0.0], slide_speed=0.004, steps=4000)
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertTrue(inside)
        self.assertEqual(tracking.search_phase, "entered")
        self.assertGreater(tracking.search_slid, 0.0)
        self.assertLess(tracking.search_slid,
                        self.config.search_max_slide_m)
        p_final = self._tcp(tracking.q).translation()
        self.assertAlmostEqual(p_final[2], X_start.translation()[2] - 0.03,
                               delta=1e-3)

    def test_caught_in_the_mouth_it_holds_still_and_presses_it_in(self):
        from novaplan_drake.diff_ik_source import search_report
        # The only way in: pressed 0.45 s on end within 1 mm of the axis
        # (the mouth, 1.2 mm lower than the rim); the circling crosses the
        # mouth in about 0.3 s.
        self.capture = 0.0
        _, tracking, inside, _ = self._run_into(
            [0.0012, 0.0], mouth_radius=0.001, steps=4000)
        self.assertTrue(inside)
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertEqual(tracking.search_phase, "entered")
        self.assertGreaterEqual(tracking.search_catches, 1)
        self.assertIn("caught in the mouth", search_report(tracking))
        # Without the hold, the circling drags it out of the mouth.
        self.setUp(DifferentialIkConfig(search_catch_hold_s=1e-3))
        self.capture = 0.0
        _, tracking, inside, _ = self._run_into(
            [0.0012, 0.0], mouth_radius=0.001, steps=4000)
        self.assertFalse(inside)
        self.assertEqual(tracking.search_phase, "given up")

    def test_the_measured_tcp_circles_even_when_pressing_pushes_it_aside(
            self):
        # The opening 1.5 mm from where it stalls, the press pushing the
        # TCP 2 mm the other way: about the command, the TCP would circle
        # 3.5 mm from the opening, beyond the spiral.
        _, tracking, inside, _ = self._run_into(
            [-0.0015, 0.0], press_push=(0.002, 0.0), steps=4000)
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertTrue(inside)
        self.assertEqual(tracking.search_phase, "entered")
        # The command leads the TCP by about the push.
        self.assertGreater(np.linalg.norm(tracking.search_correction),
                           0.001)

    def test_a_turned_opening_is_found_by_turning_and_the_turn_is_kept(self):
        X_start, tracking, inside, _ = self._run_into(
            [0.0008, 0.0], hole_turn=np.radians(2.5), steps=4000)
        self.assertEqual(tracking.status, MotionStatus.DONE, tracking.reason)
        self.assertTrue(inside)
        self.assertEqual(tracking.search_phase, "entered")
        self.assertAlmostEqual(np.degrees(tracking.search_turn), 2.5,
                               delta=1.0)
        # The rest of the descent kept the turn (and stayed upright).
        X_final = self._tcp(tracking.q)
        self.assertAlmostEqual(np.degrees(_turn_from(X_start, X_final)),
                               np.degrees(tracking.search_turn), delta=0.3)
        self.assertLess(abs(X_final.rotation().matrix()[2, 2] + 1.0), 1e-3)

    def test_the_turn_swings_small_first_then_wide(self):
        from novaplan_drake.diff_ik_source import search_turn
        config = self.config
        first = [abs(search_turn(t, config)) for t in np.linspace(
            0.0, config.search_turn_period / 2, 50)]
        later = [abs(search_turn(t, config)) for t in np.linspace(
            config.search_turn_ramp_s, config.search_turn_ramp_s
            + config.search_turn_period, 200)]
        self.assertLess(max(first), 0.5 * config.search_turn_rad)
        self.assertAlmostEqual(max(later), config.search_turn_rad,
                               delta=0.02 * config.search_turn_rad)

    def test_without_turning_a_turned_opening_is_not_found(self):
        self.setUp(DifferentialIkConfig(search_turn_rad=0.0))
        _, tracking, inside, _ = self._run_into(
            [0.0008, 0.0], hole_turn=np.radians(2.5), steps=4000)
        self.assertFalse(inside)
        self.assertEqual(tracking.search_phase, "given up")
        self.assertEqual(tracking.search_turn, 0.0)

    def test_without_a_window_there_is_no_search(self):
        _, tracking, inside, openings = self._run_into([0.0012, -0.0008],
                                                       search_window=None)
        self.assertFalse(inside)
        self.assertEqual(tracking.search_phase, "")
        self.assertEqual(openings, [])
