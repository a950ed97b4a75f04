"""Tests of the differential-IK trajectory source through Drake's harness.

The arm is replaced by a perfect follower: before each forced update the
measured state is set to the commanded one, so the tests isolate the IK.
"""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from arm_fixtures import make_model
from novaplan_drake.diff_ik_source import (
    DifferentialIkConfig,
    DifferentialIkTrajectorySource,
    StepCommand,
    check_trajectory_speeds,
    interpolate_pose,
    pose_error,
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


class TestDifferentialIkTrajectorySource(unittest.TestCase):
    def setUp(self):
        self.model = make_model()
        self.config = DifferentialIkConfig()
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


if __name__ == "__main__":
    unittest.main()
