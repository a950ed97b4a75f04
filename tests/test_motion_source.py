"""Tests of the motion source through Drake's harness, and in the station.

In the harness tests the arm is a perfect follower: before each forced
update the measured state is set to the commanded one (as in
test_diff_ik_source.py), so they isolate the source's logic. The last test
closes the loop through the station's plant and the impedance controller.
"""

import unittest

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
)

from novaplan_drake.diff_ik_source import StepCommand, pose_error
from novaplan_drake.control_stack import AddMotionSourceStack
from novaplan_drake.motion_source import (
    MotionPhase,
    MotionSource,
    MotionSourceConfig,
    grounded_pose_trajectory,
)
from novaplan_drake.planning.transit import (
    FailureKind,
    ObstacleBox,
    make_transit_collision_model,
)
from novaplan_drake.scenario import FR3_Q_READY, load_scenario
from novaplan_drake.station import (
    MakeArmControlModel,
    MakeStation,
    station_plant,
)
from novaplan_drake.types import (
    GripperSchedule,
    GroundedMotion,
    MotionSourceKind,
    MotionStatus,
)

DOWN = RotationMatrix.MakeXRotation(np.pi)
# block_red's pose in the PickPlace scenario's directives.
BLOCK_CENTER = np.array([0.5, -0.15, 0.0254])


def grasp_and_lift(motion_id=1, p_WO=BLOCK_CENTER, lift=0.06, duration=1.5):
    """Grasp at the block's centre, close, then lift (a grounded motion)."""
    times = np.linspace(0.0, duration, 31)
    fraction = np.clip((times - 0.4 * duration) / (0.6 * duration), 0, 1)
    height = lift * fraction ** 2 * (3 - 2 * fraction)
    poses = tuple(RigidTransform(DOWN, p_WO + [0, 0, z]) for z in height)
    return GroundedMotion(
        id=motion_id, source=MotionSourceKind.OBJECT, valid=True,
        times=times, X_WE=poses,
        gripper=GripperSchedule(np.array([0.0, 0.1 * duration]),
                                np.array([0.085, 0.0])))


def straight_motion(motion_id, travel, offset=(0.0, 0.0, 0.0),
                    gripper=None, duration=1.5):
    """A grounded motion from the block's centre (+ offset), straight by
    `travel` (m, world) with the TCP pointing down."""
    times = np.linspace(0.0, duration, 31)
    start = BLOCK_CENTER + np.asarray(offset)
    poses = tuple(RigidTransform(DOWN, start + np.asarray(travel) * t
                                 / duration) for t in times)
    return GroundedMotion(id=motion_id, source=MotionSourceKind.OBJECT,
                          valid=True, times=times, X_WE=poses,
                          gripper=gripper)


class MotionSourceHarness(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scenario = load_scenario(scenario_name="PickPlace",
                                     scenario_text="{cameras: {}}")
        cls.model = MakeArmControlModel(cls.scenario,
                                        MakeStation(cls.scenario))
        cls.collision_model = make_transit_collision_model(cls.scenario)

    def setUp(self):
        self.make(MotionSourceConfig())

    def tearDown(self):
        self.collision_model.set_obstacle_boxes([])

    def make(self, config, q0=FR3_Q_READY):
        self.config = config
        self.dut = MotionSource(self.model, self.collision_model, config)
        self.context = self.dut.CreateDefaultContext()
        self.q0 = np.array(q0)
        self.set_measured(self.q0)
        self.dut.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.EXECUTE)])
        self.dut.GetInputPort("grounded_motion").FixValue(
            self.context, GroundedMotion.empty())
        self.dut.ExecuteInitializationEvents(self.context)

    def set_measured(self, q):
        self.dut.GetInputPort("robot_state").FixValue(
            self.context, np.concatenate([q, np.zeros(7)]))

    def report(self):
        return self.dut.GetOutputPort("motion_report").Eval(self.context)

    def q_desired(self):
        return self.dut.GetOutputPort("q_desired").Eval(self.context)

    def step(self, count, follow=lambda q: q, on_step=None):
        """Forced updates at the source's period, the arm following.

        Returns the phases seen, in order.
        """
        phases = []
        for _ in range(count):
            self.set_measured(follow(self.q_desired()))
            scratch = self.context.Clone()
            self.dut.CalcForcedUnrestrictedUpdate(
                context=self.context, state=scratch.get_mutable_state())
            self.context.SetTimeStateAndParametersFrom(scratch)
            self.context.SetTime(self.context.get_time()
                                 + self.config.ik.period)
            report = self.report()
            if on_step is not None:
                on_step(report)
            if not phases or phases[-1] != report.phase:
                phases.append(report.phase)
            if report.status in (MotionStatus.DONE, MotionStatus.FAILED):
                break
        return phases

    def knocked_in(self, phase, dq=(0.3, 0, 0, 0, 0, 0, 0)):
        """A `follow` for step(): as `phase` starts the arm is knocked `dq`
        off its command and stays there (a blocked or stuck arm); and the
        list that holds where, empty until it happened."""
        stuck = []

        def follow(q):
            if self.report().phase != phase:
                return q
            if not stuck:
                stuck.append(q + np.asarray(dq, dtype=float))
            return stuck[0]
        return follow, stuck

    def tcp(self, q):
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, q)
        return self.model.tcp_frame().CalcPoseInWorld(context)


class TestMotionSource(MotionSourceHarness):
    def test_ports_match_the_differential_ik_source(self):
        """The drop-in port names and sizes, no feedthrough to the status."""
        for name in ("q_desired", "v_desired", "a_desired"):
            self.assertEqual(self.dut.GetOutputPort(name).size(), 7)
        self.assertEqual(self.dut.GetOutputPort("gripper_opening").size(), 1)
        self.assertEqual(self.dut.GetOutputPort("motion_status").size(), 1)
        self.assertEqual(self.dut.GetInputPort("robot_state").size(), 14)
        self.assertEqual(self.dut.GetInputPort("step_command").size(), 1)
        self.dut.GetInputPort("grounded_motion")
        self.dut.GetOutputPort("motion_report")
        self.assertFalse(self.dut.HasDirectFeedthrough(
            self.dut.GetInputPort("grounded_motion").get_index(),
            self.dut.GetOutputPort("motion_status").get_index()))

    def test_initialization_holds_the_measured_posture(self):
        """After initialization the command is the measured q, status idle."""
        np.testing.assert_allclose(self.q_desired(), self.q0)
        self.assertEqual(
            self.dut.GetOutputPort("motion_status").Eval(self.context)[0],
            MotionStatus.IDLE)
        self.assertEqual(self.report().phase, MotionPhase.IDLE)

    def test_valid_motion_runs_transit_track_retreat_done(self):
        """A grasp-and-lift runs transit, approach, track, retreat, done."""
        motion = grasp_and_lift()
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        openings = []
        phases = self.step(2000, on_step=lambda report: openings.append(
            self.dut.GetOutputPort("gripper_opening").Eval(
                self.context)[0]))
        report = self.report()
        self.assertEqual(report.status, MotionStatus.DONE, report.reason)
        self.assertEqual(phases, [MotionPhase.TRANSIT, MotionPhase.APPROACH,
                                  MotionPhase.TRACK, MotionPhase.RETREAT,
                                  MotionPhase.DONE])
        self.assertEqual(set(report.phase_durations),
                         {"transit", "approach", "track", "retreat"})
        self.assertTrue(report.transit.success)
        self.assertIn("planning", report.timings)
        # Open on the way in, closed by the schedule, closed at the end.
        self.assertEqual(openings[0], 0.085)
        self.assertEqual(openings[-1], 0.0)
        # The TCP ends 10 cm above the motion's last pose.
        X_WE = self.tcp(self.q_desired())
        expected = motion.X_WE[-1].translation() + [0, 0, 0.10]
        np.testing.assert_allclose(X_WE.translation(), expected, atol=2e-3)
        # The same motion is not started again.
        q_done = self.q_desired()
        self.step(5)
        self.assertEqual(self.report().status, MotionStatus.DONE)
        np.testing.assert_allclose(self.q_desired(), q_done)

    def test_a_motion_starts_from_the_held_command_not_the_sagging_arm(self):
        """The transit begins where the command is: an arm 10 mrad under
        its command (pressing on something) does not make the command
        jump (the safety filter refuses 2.6 mrad a millisecond)."""
        sag = np.zeros(7)
        sag[1] = -0.010
        held = self.q_desired().copy()
        self.set_measured(held + sag)
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          grasp_and_lift())
        steps = []
        previous = [held]

        def record(report):
            q = self.q_desired().copy()
            steps.append(np.max(np.abs(q - previous[0])))
            previous[0] = q
        self.step(3, follow=lambda q: q + sag, on_step=record)
        self.assertEqual(self.report().phase, MotionPhase.TRANSIT)
        self.assertLess(max(steps), 0.002, steps)

    def test_return_configuration_adds_a_transit_home(self):
        """With a return configuration the motion ends back at it."""
        self.make(MotionSourceConfig(return_configuration=list(FR3_Q_READY)))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          grasp_and_lift())
        phases = self.step(4000)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.DONE, report.reason)
        self.assertEqual(phases, [MotionPhase.TRANSIT, MotionPhase.APPROACH,
                                  MotionPhase.TRACK, MotionPhase.RETREAT,
                                  MotionPhase.RETURN, MotionPhase.DONE])
        self.assertIn("return", report.phase_durations)
        np.testing.assert_allclose(self.q_desired(), FR3_Q_READY, atol=0.02)
        with self.assertRaisesRegex(ValueError, "return_configuration"):
            MotionSource(self.model, self.collision_model,
                         MotionSourceConfig(return_configuration=[0.0]))
        for name, value in (("failure_backoff_distance", -0.01),
                            ("release_time", float("nan"))):
            with self.assertRaisesRegex(ValueError, name):
                MotionSource(self.model, self.collision_model,
                             MotionSourceConfig(**{name: value}))

    def test_transit_command_is_smooth_and_collision_free(self):
        """Around a planted box the transit's q/v/a agree and stay free."""
        self.collision_model.set_obstacle_boxes([ObstacleBox(
            "post", (0.08, 0.08, 0.5), RigidTransform([0.31, 0.0, 0.35]))])
        q0 = np.array(FR3_Q_READY)
        q0[0] = -1.2
        self.make(MotionSourceConfig(), q0=q0)
        motion = grasp_and_lift(p_WO=np.array([0.3, 0.3, 0.0254]))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        samples = []

        def record(report):
            if report.phase == MotionPhase.TRANSIT:
                samples.append(self.q_desired().copy())

        self.step(600, on_step=record)
        report = self.report()
        self.assertTrue(report.transit.success, report.reason)
        self.assertTrue(report.transit.used_planner)
        self.assertGreater(len(samples), 50)
        with self.collision_model.padding_as(0.0):
            self.assertTrue(all(self.collision_model.is_collision_free(
                q, 0.085) for q in samples))
        steps = np.diff(np.array(samples), axis=0) / self.config.ik.period
        velocity_limits = 0.5 * self.model.velocity_limits()[1]
        self.assertTrue(np.all(np.abs(steps) <= velocity_limits * 1.01))

    def test_invalid_motion_fails_with_its_reason(self):
        """A rejected GroundedMotion fails with its reason, nothing moves."""
        self.dut.GetInputPort("grounded_motion").FixValue(
            self.context, GroundedMotion.rejected(4, "hand out of view"))
        self.step(3)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failure_kind, FailureKind.REJECTED)
        self.assertIn("hand out of view", report.reason)
        self.assertEqual(report.motion_id, 4)
        np.testing.assert_allclose(self.q_desired(), self.q0, atol=1e-12)

    def test_unreachable_first_pose_fails_before_moving(self):
        """An unreachable first pose is an IK failure, reported, no motion."""
        motion = grasp_and_lift(p_WO=np.array([1.5, 0.0, 0.3]))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        self.step(3)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertTrue(report.reason.startswith(
            "IK failure: no collision-free configuration for the first "
            "pose"), report.reason)
        self.assertEqual(report.failed_phase, MotionPhase.PLANNING)
        np.testing.assert_allclose(self.q_desired(), self.q0, atol=1e-12)

    def test_motion_into_the_table_is_refused(self):
        """A path that drives the fingers into the table fails up front."""
        motion = grasp_and_lift(lift=-0.06)
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        self.step(3)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failure_kind, FailureKind.COLLISION,
                         report.reason)
        self.assertIn("table_top", report.reason)

    def test_collision_while_tracking_is_caught(self):
        """A path through a planted wall fails up front, or while tracked."""
        self.collision_model.set_obstacle_boxes([ObstacleBox(
            "wall", (0.12, 0.02, 0.08), RigidTransform([0.5, -0.05, 0.04]))])
        motion = straight_motion(6, [0, 0.2, 0])
        for samples, failed_phase in ((5, MotionPhase.PLANNING),
                                      (0, MotionPhase.TRACK)):
            self.make(MotionSourceConfig(reachability_samples=samples))
            self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                              motion)
            self.step(2000)
            report = self.report()
            self.assertEqual(report.status, MotionStatus.FAILED)
            self.assertEqual(report.failure_kind, FailureKind.COLLISION,
                             report.reason)
            self.assertEqual(report.failed_phase, failed_phase)
            self.assertIn("an obstacle box", report.reason)

    def test_a_collision_ahead_holds_the_command_without_a_jump(self):
        """A track stopped on a foreseen collision holds the command where
        the safety filter last saw it: at no update does the command move
        more than the filter's velocity limit allows in one of its 1 ms
        periods. (Held where it was one 5 ms update before, it jumped back
        that period's motion; the filter refused that, then each held where
        the other was not, and the back-off never moved.)"""
        self.collision_model.set_obstacle_boxes([ObstacleBox(
            "wall", (0.12, 0.02, 0.08), RigidTransform([0.5, -0.05, 0.04]))])
        # 20 cm in 0.4 s: fast enough that a period's motion is a jump.
        motion = straight_motion(21, [0, 0.2, 0], duration=0.4)
        self.make(MotionSourceConfig(reachability_samples=0))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        _, velocity_upper = self.model.velocity_limits()
        filter_period = 0.001
        jumps, speeds = [], []
        for _ in range(2000):
            self.set_measured(self.q_desired())
            q_before = self.q_desired()
            scratch = self.context.Clone()
            self.dut.CalcForcedUnrestrictedUpdate(
                context=self.context, state=scratch.get_mutable_state())
            self.context.SetTimeStateAndParametersFrom(scratch)
            # The same instant, the updated state: what the filter sees
            # next, less what it saw.
            jumps.append(np.abs(self.q_desired() - q_before)
                         / velocity_upper)
            q_then = self.q_desired()
            self.context.SetTime(self.context.get_time()
                                 + self.config.ik.period)
            speeds.append(np.max(np.abs(self.q_desired() - q_then)
                                 / self.config.ik.period / velocity_upper))
            if self.report().status == MotionStatus.FAILED:
                break
        report = self.report()
        self.assertEqual(report.failure_kind, FailureKind.COLLISION,
                         report.reason)
        self.assertEqual(report.failed_phase, MotionPhase.TRACK)
        # As it stopped the arm moved fast enough that a period's motion
        # back would have been refused (more than the filter's period's
        # worth at its limit)...
        self.assertGreater(speeds[-2] * self.config.ik.period,
                           1.2 * filter_period)
        # ...and no update moved the command by a filter step's worth.
        self.assertLess(float(np.max(jumps)), filter_period)
        with self.collision_model.padding_as(
                -self.config.tracking_collision_tolerance):
            self.assertTrue(self.collision_model.is_collision_free(
                self.q_desired(), 0.085))

    def test_failure_with_a_ready_pose_releases_backs_off_and_returns(self):
        """With a return configuration, a motion stopped on a foreseen
        collision mid-track lets go, backs off up its tool axis and goes
        back to the ready pose before the failure is reported; with no
        back-off distance it is reported where the arm stopped."""
        # A low wall: 6 cm up, the fingers are clear of it.
        self.collision_model.set_obstacle_boxes([ObstacleBox(
            "wall", (0.12, 0.02, 0.04), RigidTransform([0.5, -0.05, 0.02]))])
        motion = straight_motion(7, [0, 0.2, 0], gripper=GripperSchedule(
            np.array([0.0, 0.1]), np.array([0.085, 0.0])))
        for distance in (0.06, 0.0):
            self.make(MotionSourceConfig(
                reachability_samples=0, failure_backoff_distance=distance,
                return_configuration=list(FR3_Q_READY)))
            self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                              motion)
            statuses, backoff_tcp = [], []

            def record(report):
                statuses.append(report.status)
                if report.phase == MotionPhase.BACKOFF:
                    backoff_tcp.append(self.tcp(self.q_desired()))
            phases = self.step(5000, on_step=record)
            report = self.report()
            self.assertEqual(report.status, MotionStatus.FAILED)
            self.assertEqual(report.failure_kind, FailureKind.COLLISION,
                             report.reason)
            self.assertEqual(report.failed_phase, MotionPhase.TRACK)
            self.assertIn("an obstacle box", report.reason)
            # FAILED is reported once, at the end.
            self.assertEqual(statuses.count(MotionStatus.FAILED), 1)
            opening = self.dut.GetOutputPort("gripper_opening").Eval(
                self.context)[0]
            if distance == 0.0:
                self.assertEqual(phases[-2:], [MotionPhase.TRACK,
                                               MotionPhase.FAILED])
                self.assertEqual(opening, 0.0)
                continue
            self.assertEqual(phases[-4:], [
                MotionPhase.TRACK, MotionPhase.BACKOFF, MotionPhase.RETURN,
                MotionPhase.FAILED])
            self.assertEqual(opening, 0.085)
            np.testing.assert_allclose(self.q_desired(), FR3_Q_READY,
                                       atol=0.02)
            self.assertIn("backoff", report.phase_durations)
            self.assertIn("return", report.phase_durations)
            self.assertTrue(any("returned to the ready pose" in note
                                for note in report.notes), report.notes)
            # Straight up the tool axis (down, for this grasp) by 6 cm,
            # the orientation kept.
            rise = (backoff_tcp[-1].translation()
                    - backoff_tcp[0].translation())
            np.testing.assert_allclose(rise, [0, 0, 0.06], atol=3e-3)
            self.assertLess(backoff_tcp[0].rotation().InvertAndCompose(
                backoff_tcp[-1].rotation()).ToAngleAxis().angle(), 0.01)

    def test_a_return_that_cannot_start_reports_the_first_failure(self):
        """Backed off but still beside a tall wall, the return cannot
        start: the first failure is reported, with why it stayed."""
        self.collision_model.set_obstacle_boxes([ObstacleBox(
            "wall", (0.12, 0.02, 0.16), RigidTransform([0.5, -0.05, 0.08]))])
        motion = straight_motion(8, [0, 0.2, 0])
        self.make(MotionSourceConfig(reachability_samples=0,
                                     return_configuration=list(FR3_Q_READY)))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        phases = self.step(5000)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failed_phase, MotionPhase.TRACK)
        self.assertIn("track of motion 8", report.reason)
        self.assertEqual(phases[-2:], [MotionPhase.BACKOFF,
                                       MotionPhase.FAILED])
        self.assertTrue(any(note.startswith("no return to the ready pose")
                            for note in report.notes), report.notes)

    def test_a_retreat_that_stops_ends_the_motion_done(self):
        """The track is the step's work: a retreat that stops (here the arm
        is knocked 0.3 rad off its command as the retreat starts, as the
        back-off is below) ends the motion done from where the arm is,
        the stop in the notes, and the return still runs; with the option
        off it is the motion's failure."""
        motion = straight_motion(11, [0, 0.1, 0])
        for ends_done, ready in ((True, []), (True, list(FR3_Q_READY)),
                                 (False, [])):
            self.make(MotionSourceConfig(
                reachability_samples=0, return_configuration=ready,
                failure_backoff_distance=0.0,
                retreat_failure_ends_done=ends_done))
            self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                              motion)
            follow, stuck = self.knocked_in(MotionPhase.RETREAT)
            phases = self.step(5000, follow=follow)
            report = self.report()
            self.assertTrue(stuck)
            if not ends_done:
                self.assertEqual(report.status, MotionStatus.FAILED)
                self.assertEqual(report.failed_phase, MotionPhase.RETREAT)
                continue
            self.assertEqual(report.status, MotionStatus.DONE, report.reason)
            self.assertTrue(any(note.startswith("the retreat stopped:")
                                for note in report.notes), report.notes)
            expected = ([MotionPhase.RETREAT, MotionPhase.RETURN,
                         MotionPhase.DONE] if ready else
                        [MotionPhase.TRACK, MotionPhase.RETREAT,
                         MotionPhase.DONE])
            self.assertEqual(phases[-3:], expected)
            if ready:
                np.testing.assert_allclose(self.q_desired(), FR3_Q_READY,
                                           atol=0.02)

    def test_a_retreat_stopped_by_a_collision_holds_the_free_command(self):
        """A plate planted over the gripper once the retreat begins stops
        it on a foreseen collision: the motion ends done, holding the last
        command that was free, not the one that collides."""
        motion = straight_motion(12, [0, 0.1, 0])
        self.collision_model.set_obstacle_boxes([])
        self.make(MotionSourceConfig(reachability_samples=0))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        planted = []

        def plant_a_plate(report):
            if report.phase != MotionPhase.RETREAT or planted:
                return
            # 14 cm over the TCP: clear of the gripper where the retreat
            # starts, in its way 10 cm up.
            p = self.tcp(self.q_desired()).translation()
            self.collision_model.set_obstacle_boxes([ObstacleBox(
                "plate", (0.3, 0.3, 0.01),
                RigidTransform(p + [0.0, 0.0, 0.14]))])
            planted.append(p)
        self.step(5000, on_step=plant_a_plate)
        report = self.report()
        self.assertTrue(planted)
        self.assertEqual(report.status, MotionStatus.DONE, report.reason)
        self.assertTrue(any(note.startswith("the retreat stopped:")
                            and "an obstacle box" in note
                            for note in report.notes), report.notes)
        with self.collision_model.padding_as(
                -self.config.tracking_collision_tolerance):
            self.assertTrue(self.collision_model.is_collision_free(
                self.q_desired(), 0.085))
        self.collision_model.set_obstacle_boxes([])

    def test_a_back_off_leaves_the_contact_it_starts_in(self):
        """The failed motion left the fingers pressed into something (the
        assembly's board): the back-off must still run up out of it and
        the arm return; a contact it did not start in still stops it."""
        motion = straight_motion(10, [0.6, 0, 0], offset=(0, 0, 0.1))
        for new_contact in (False, True):
            self.collision_model.set_obstacle_boxes([])
            self.make(MotionSourceConfig(
                reachability_samples=0,
                return_configuration=list(FR3_Q_READY)))
            self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                              motion)
            placed, backing_off = [], []

            def press_in(report):
                if report.phase != MotionPhase.BACKOFF or placed:
                    return
                backing_off.append(report.phase)
                # With a new contact the slab comes only after the
                # back-off's first check (it holds still while the gripper
                # opens): the back-off did not start in it.
                if new_contact and len(backing_off) < 3:
                    return
                # A slab around the fingertips where the back-off starts,
                # wider than the open fingers: 6 cm up the tool axis they
                # are clear of it.
                p = self.tcp(self.q_desired()).translation()
                self.collision_model.set_obstacle_boxes([ObstacleBox(
                    "slab", (0.14, 0.14, 0.02), RigidTransform(p))])
                placed.append(p)
            phases = self.step(5000, on_step=press_in)
            report = self.report()
            self.assertTrue(placed)
            self.assertEqual(report.status, MotionStatus.FAILED)
            self.assertIn("track of motion 10", report.reason)
            started_in_contact = any(
                "backing off out of contact (" in note
                and "an obstacle box" in note for note in report.notes)
            self.assertEqual(started_in_contact, not new_contact,
                             report.notes)
            if new_contact:
                self.assertTrue(any("the backoff stopped" in note
                                    and "an obstacle box" in note
                                    for note in report.notes), report.notes)
                continue
            self.assertEqual(phases[-4:], [MotionPhase.TRACK,
                                           MotionPhase.BACKOFF,
                                           MotionPhase.RETURN,
                                           MotionPhase.FAILED],
                             (report.reason, report.notes))
            self.assertTrue(any("released and backed off" in note
                                for note in report.notes), report.notes)
            self.assertFalse(any("the backoff stopped" in note
                                 for note in report.notes), report.notes)
            np.testing.assert_allclose(self.q_desired(), FR3_Q_READY,
                                       atol=0.02)

    def test_a_back_off_that_cannot_move_still_returns(self):
        """A track that runs out of reach fails; a back-off that then
        stops (here the arm is knocked 0.3 rad off its command as it
        starts) is followed by the return anyway: the transit needs no
        straight line. The first failure is what is reported."""
        motion = straight_motion(9, [0.6, 0, 0], offset=(0, 0, 0.1))
        self.make(MotionSourceConfig(reachability_samples=0,
                                     return_configuration=list(FR3_Q_READY)))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        follow, _ = self.knocked_in(MotionPhase.BACKOFF)
        phases = self.step(5000, follow=follow)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failed_phase, MotionPhase.TRACK)
        self.assertIn("track of motion 9", report.reason)
        self.assertEqual(report.failure_kind, FailureKind.IK, report.reason)
        self.assertEqual(phases[-4:], [MotionPhase.TRACK, MotionPhase.BACKOFF,
                                       MotionPhase.RETURN,
                                       MotionPhase.FAILED])
        self.assertTrue(any("the backoff stopped" in note
                            for note in report.notes), report.notes)
        self.assertTrue(any("returned to the ready pose" in note
                            for note in report.notes), report.notes)
        np.testing.assert_allclose(self.q_desired(), FR3_Q_READY, atol=0.02)

    def test_hold_command_does_not_start(self):
        """With step_command HOLD a new motion is not started."""
        self.dut.GetInputPort("step_command").FixValue(
            self.context, [float(StepCommand.HOLD)])
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          grasp_and_lift())
        self.step(3)
        self.assertEqual(self.report().status, MotionStatus.IDLE)

    def test_blocked_arm_fails_as_a_collision(self):
        """If the arm stops following the transit, the motion fails."""
        motion = grasp_and_lift(p_WO=np.array([0.3, 0.3, 0.0254]))
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        self.step(400, follow=lambda q: self.q0)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failure_kind, FailureKind.COLLISION)
        self.assertIn("does not follow the transit", report.reason)

    def test_arm_short_of_the_transit_goal_times_out(self):
        """An arm that stays 0.05 rad short of the goal is a timeout."""
        motion = grasp_and_lift()
        self.dut.GetInputPort("grounded_motion").FixValue(self.context,
                                                          motion)
        offset = np.r_[0.05, np.zeros(6)]
        self.step(1000, follow=lambda q: q + offset)
        report = self.report()
        self.assertEqual(report.status, MotionStatus.FAILED)
        self.assertEqual(report.failure_kind, FailureKind.TIMEOUT,
                         report.reason)
        self.assertEqual(report.failed_phase, MotionPhase.TRANSIT)

    def test_grounded_times_are_shifted_with_the_schedule(self):
        """A motion whose times start at 2 s runs from 0, schedule too."""
        motion = grasp_and_lift()
        shifted = GroundedMotion(
            id=2, source=motion.source, valid=True, times=motion.times + 2.0,
            X_WE=motion.X_WE, gripper=GripperSchedule(
                motion.gripper.times + 2.0, motion.gripper.openings))
        trajectory = grounded_pose_trajectory(shifted)
        self.assertEqual(trajectory.times[0], 0.0)
        self.assertEqual(trajectory.gripper.opening_at(0.1), 0.085)
        self.assertEqual(trajectory.gripper.opening_at(0.2), 0.0)


class TestMotionSourceInTheStation(unittest.TestCase):
    def test_the_command_turn_cap_is_the_safety_filter_s(self):
        """The source's differential IK caps the command's turn rate at
        the scenario's safety.max_tcp_rotational_speed (one setting), and
        leaves the FR3's limit where the filter is off."""
        import dataclasses as dc
        from novaplan_drake.control_stack import ik_config_for
        scenario = load_scenario(scenario_name="PickPlace",
                                 scenario_text="{cameras: {}}")
        self.assertEqual(ik_config_for(scenario).max_command_rotational_speed,
                         scenario.safety.max_tcp_rotational_speed)
        slow = dc.replace(scenario, safety=dc.replace(
            scenario.safety, max_tcp_rotational_speed=1.2))
        builder = DiagramBuilder()
        station = builder.AddNamedSystem("station", MakeStation(slow))
        stack = AddMotionSourceStack(builder, station, slow,
                                     MakeArmControlModel(slow, station))
        self.assertEqual(
            stack.motion_source.config.ik.max_command_rotational_speed, 1.2)
        off = dc.replace(slow, safety=dc.replace(slow.safety,
                                                 enabled=False))
        self.assertEqual(ik_config_for(off).max_command_rotational_speed,
                         2.5)

    def test_grasp_and_lift_closes_the_loop(self):
        """In the station, the source grasps and lifts the block: done."""
        scenario = load_scenario(scenario_name="PickPlace",
                                 scenario_text="{cameras: {}}")
        builder = DiagramBuilder()
        station = builder.AddNamedSystem("station", MakeStation(scenario))
        config = MotionSourceConfig(approach_distance=0.06,
                                    retreat_height=0.05)
        stack = AddMotionSourceStack(
            builder, station, scenario,
            MakeArmControlModel(scenario, station), config)
        motion = builder.AddSystem(ConstantValueSource(
            AbstractValue.Make(grasp_and_lift(motion_id=3))))
        command = builder.AddSystem(ConstantVectorSource(
            [float(StepCommand.EXECUTE)]))
        source = stack.motion_source
        builder.Connect(motion.get_output_port(),
                        source.GetInputPort("grounded_motion"))
        builder.Connect(command.get_output_port(),
                        source.GetInputPort("step_command"))
        diagram = builder.Build()
        simulator = Simulator(diagram)
        ApplySimulatorConfig(scenario.simulator_config, simulator)
        root = simulator.get_mutable_context()
        source_context = source.GetMyContextFromRoot(root)
        simulator.Initialize()
        report = None
        while root.get_time() < 8.0:
            simulator.AdvanceTo(root.get_time() + 0.25)
            report = source.GetOutputPort("motion_report").Eval(
                source_context)
            if report.status in (MotionStatus.DONE, MotionStatus.FAILED):
                break
        self.assertEqual(report.status, MotionStatus.DONE, report.reason)
        # Ground truth, for the test's verdict only: the block came along.
        plant = station_plant(station)
        plant_context = plant.GetMyContextFromRoot(root)
        X_WO = plant.EvalBodyPoseInWorld(plant_context,
                                         plant.GetBodyByName("block_red"))
        self.assertGreater(X_WO.translation()[2] - BLOCK_CENTER[2], 0.08)
        # The arm tracked its command closely at the end.
        state = station.GetOutputPort("fr3.state_estimated").Eval(
            station.GetMyContextFromRoot(root))
        X_WE_measured = stack.collision_model.tcp_pose(state[:7])
        X_WE_command = stack.collision_model.tcp_pose(
            source.GetOutputPort("q_desired").Eval(source_context))
        self.assertLess(pose_error(X_WE_measured, X_WE_command)[0], 0.01)


if __name__ == "__main__":
    unittest.main()
