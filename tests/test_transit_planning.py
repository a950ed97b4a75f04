"""Tests of the transit planner's plain functions (planning/transit.py).

The collision model is built from the PickPlace scenario's model files, as
the motion source builds it; the arm model comes from the station, as the
control stack's does.
"""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from novaplan_drake.planning.transit import (
    FR3_MAX_JOINT_ACCELERATION,
    FailureKind,
    HeldObjectBox,
    ObstacleBox,
    TransitConfig,
    find_colliding_edge,
    make_transit_collision_model,
    path_length,
    plan_joint_path,
    plan_transit,
    plan_transit_to_configuration,
    shortcut_path,
    time_parameterize_path,
    transit_limits,
)
from novaplan_drake.scenario import FR3_Q_READY, load_scenario
from novaplan_drake.station import MakeArmControlModel, MakeStation

# A post in front of the arm that the gripper hits when joint 1 swings
# from -1.2 to 1.2 rad at the ready posture.
POST = ObstacleBox("post", (0.08, 0.08, 0.5), RigidTransform([0.31, 0, 0.35]))
DOWN = RotationMatrix.MakeXRotation(np.pi)


def swing(q1):
    q = np.array(FR3_Q_READY)
    q[0] = q1
    return q


class TransitTestCase(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scenario = load_scenario(scenario_name="PickPlace",
                                     scenario_text="{cameras: {}}")
        cls.model = MakeArmControlModel(cls.scenario,
                                        MakeStation(cls.scenario))
        cls.collision_model = make_transit_collision_model(cls.scenario)
        cls.lower, cls.upper = cls.model.position_limits()

    def tearDown(self):
        self.collision_model.set_obstacle_boxes([])
        self.collision_model.set_held_object(None)


class TestCollisionModel(TransitTestCase):
    def test_tcp_agrees_with_the_arm_model(self):
        """The checker's TCP is the controller model's TCP."""
        q = np.array(FR3_Q_READY)
        plant = self.model.plant
        context = plant.CreateDefaultContext()
        plant.SetPositions(context, q)
        X_WE = self.model.tcp_frame().CalcPoseInWorld(context)
        np.testing.assert_allclose(
            self.collision_model.tcp_pose(q).GetAsMatrix4(),
            X_WE.GetAsMatrix4(), atol=1e-9)

    def test_table_is_an_obstacle_and_blocks_are_not(self):
        """The static table collides; a free block at its start pose not."""
        with self.collision_model.padding_as(0.0):
            at_block = plan_transit(
                self.model, self.collision_model, np.array(FR3_Q_READY),
                RigidTransform(DOWN, [0.5, -0.15, 0.0254]), 0.085)
        self.assertTrue(at_block.success, at_block.reason)
        # With the fingers closed they would be inside block_red at its
        # directive pose: still free, the block is not an obstacle.
        with self.collision_model.padding_as(0.0):
            self.assertTrue(self.collision_model.is_collision_free(
                at_block.q_goal, 0.0))
        # Lowering the TCP 5 cm puts the fingers into the table.
        with self.collision_model.padding_as(0.0):
            below = plan_transit(
                self.model, self.collision_model, np.array(FR3_Q_READY),
                RigidTransform(DOWN, [0.5, -0.15, -0.03]), 0.085)
        self.assertFalse(below.success)
        self.assertIn("table_top", below.reason)

    def test_held_object_moves_with_the_gripper(self):
        """A held 10 cm box under the TCP makes a low pose collide."""
        with self.collision_model.padding_as(0.0):
            plan = plan_transit(
                self.model, self.collision_model, np.array(FR3_Q_READY),
                RigidTransform(DOWN, [0.5, 0.1, 0.06]), 0.0)
        self.assertTrue(plan.success, plan.reason)
        self.assertTrue(self.collision_model.is_collision_free(plan.q_goal,
                                                               0.0))
        self.collision_model.set_held_object(HeldObjectBox(
            (0.05, 0.05, 0.10), RigidTransform([0, 0, 0.03])))
        self.assertFalse(self.collision_model.is_collision_free(plan.q_goal,
                                                                0.0))
        self.assertIn("table_top", self.collision_model.describe_collisions(
            plan.q_goal, 0.0))


class TestTransitPlanning(TransitTestCase):
    def test_transit_avoids_a_planted_obstacle(self):
        """The straight path hits the post; the planned one goes around."""
        self.collision_model.set_obstacle_boxes([POST])
        q_start, q_goal = swing(-1.2), swing(1.2)
        self.assertTrue(self.collision_model.is_collision_free(q_start))
        self.assertTrue(self.collision_model.is_collision_free(q_goal))
        self.assertFalse(self.collision_model.is_edge_collision_free(
            q_start, q_goal))
        plan = plan_transit_to_configuration(
            self.model, self.collision_model, q_start, q_goal, 0.085)
        self.assertTrue(plan.success, plan.reason)
        self.assertTrue(plan.used_planner)
        np.testing.assert_allclose(plan.waypoints[0], q_start)
        np.testing.assert_allclose(plan.waypoints[-1], q_goal)
        # Every edge passes the checker's own edge test.
        self.assertEqual(find_colliding_edge(self.collision_model,
                                             plan.waypoints, 0.085), -1)
        for q_a, q_b in zip(plan.waypoints[:-1], plan.waypoints[1:]):
            self.assertTrue(self.collision_model.checker
                            .CheckEdgeCollisionFree(
                                self.collision_model.full_configuration(q_a),
                                self.collision_model.full_configuration(q_b)))
        # The timed trajectory, sampled densely, stays free and leaves the
        # straight line (it goes around the post).
        trajectory = plan.trajectory
        times = np.linspace(0, trajectory.duration, 200)
        q_samples = np.array([trajectory.position(t) for t in times])
        self.assertTrue(all(self.collision_model.is_collision_free(q)
                            for q in q_samples))
        fractions = (q_samples[:, 0] - q_start[0]) / (q_goal[0] - q_start[0])
        straight = q_start + np.outer(fractions, q_goal - q_start)
        self.assertGreater(np.max(np.abs(q_samples - straight)), 0.2)

    def test_same_inputs_give_the_same_path(self):
        """OMPL is seeded from the config: a repeated plan is identical."""
        self.collision_model.set_obstacle_boxes([POST])
        plans = [plan_transit_to_configuration(
            self.model, self.collision_model, swing(-1.2), swing(1.2), 0.085,
            TransitConfig(seed=5)) for _ in range(2)]
        np.testing.assert_array_equal(plans[0].raw_waypoints,
                                      plans[1].raw_waypoints)
        np.testing.assert_array_equal(plans[0].waypoints,
                                      plans[1].waypoints)

    def test_shortcutting_shortens_the_path(self):
        """Shortcutting the raw RRTConnect path shortens it, still free."""
        self.collision_model.set_obstacle_boxes([POST])
        q_start, q_goal = swing(-1.2), swing(1.2)
        with self.collision_model.padding_as(0.01):
            raw = plan_joint_path(self.collision_model, q_start, q_goal,
                                  0.085, self.lower, self.upper)
            self.assertTrue(raw.success, raw.reason)
            self.assertGreater(len(raw.waypoints), 2)
            short = shortcut_path(self.collision_model, raw.waypoints, 0.085,
                                  iterations=60, seed=0)
            self.assertEqual(find_colliding_edge(self.collision_model,
                                                 short, 0.085), -1)
        self.assertLess(path_length(short), path_length(raw.waypoints) - 0.1)
        np.testing.assert_allclose(short[0], q_start)
        np.testing.assert_allclose(short[-1], q_goal)

    def test_time_parameterization_respects_the_limits(self):
        """Sampled speed and acceleration stay within the FR3's limits."""
        self.collision_model.set_obstacle_boxes([POST])
        config = TransitConfig(velocity_fraction=0.8,
                               acceleration_fraction=0.8,
                               max_tcp_angular_speed=100.0)
        plan = plan_transit_to_configuration(
            self.model, self.collision_model, swing(-1.2), swing(1.2), 0.085,
            config)
        self.assertTrue(plan.success, plan.reason)
        trajectory = plan.trajectory
        velocity_limits, acceleration_limits, _ = transit_limits(self.model,
                                                                 config)
        # The fractions are of the FR3's own limits.
        np.testing.assert_allclose(
            velocity_limits, 0.8 * self.model.velocity_limits()[1])
        np.testing.assert_allclose(acceleration_limits,
                                   0.8 * FR3_MAX_JOINT_ACCELERATION)
        dt = 1e-3
        times = np.arange(0.0, trajectory.duration + dt, dt)
        q = np.array([trajectory.position(t) for t in times])
        v = np.diff(q, axis=0) / dt
        a = np.diff(v, axis=0) / dt
        self.assertTrue(np.all(np.abs(v) <= velocity_limits * 1.001))
        self.assertTrue(np.all(np.abs(a) <= acceleration_limits * 1.01))
        # Some joint uses most of a limit (the timing is not lazy).
        self.assertGreater(np.max(np.abs(v) / velocity_limits), 0.9)
        # The analytic derivatives agree with the samples; rest at the ends.
        for t in (0.3 * trajectory.duration, 0.7 * trajectory.duration):
            index = int(round(t / dt))
            np.testing.assert_allclose(trajectory.velocity(times[index]),
                                       (q[index + 1] - q[index - 1])
                                       / (2 * dt), atol=1e-3)
        np.testing.assert_allclose(trajectory.velocity(0.0), 0.0)
        np.testing.assert_allclose(
            trajectory.velocity(trajectory.duration), 0.0)
        np.testing.assert_allclose(trajectory.position(trajectory.duration),
                                   plan.waypoints[-1])

    def test_tcp_angular_speed_is_bounded(self):
        """The sum of the joint speeds (a bound on the TCP's angular
        speed) stays within max_tcp_angular_speed, and the TCP's angular
        speed computed with the arm model does too."""
        self.collision_model.set_obstacle_boxes([POST])
        config = TransitConfig(velocity_fraction=0.8,
                               acceleration_fraction=0.8,
                               max_tcp_angular_speed=1.5)
        plan = plan_transit_to_configuration(
            self.model, self.collision_model, swing(-1.2), swing(1.2), 0.085,
            config)
        self.assertTrue(plan.success, plan.reason)
        trajectory = plan.trajectory
        times = np.linspace(0.0, trajectory.duration, 400)
        sums = [np.abs(trajectory.velocity(t)).sum() for t in times]
        self.assertLessEqual(max(sums), 1.5 * 1.001)
        self.assertGreater(max(sums), 1.4)  # binding, not lazy
        # Without the bound the same path turns the TCP faster.
        fast = time_parameterize_path(plan.waypoints, *transit_limits(
            self.model, config))
        self.assertGreater(max(np.abs(fast.velocity(t)).sum()
                               for t in np.linspace(0, fast.duration, 400)),
                           1.6)

    def test_bad_tcp_angular_speed_is_named(self):
        """A non-positive TCP angular speed bound is refused by name."""
        waypoints = np.array([np.zeros(7), np.r_[1.0, np.zeros(6)]])
        with self.assertRaisesRegex(ValueError, "max_tcp_angular_speed"):
            time_parameterize_path(waypoints, np.ones(7), np.ones(7),
                                   np.ones(7), max_speed_sum=0.0)

    def test_segment_timing_is_limit_bound(self):
        """A single segment takes exactly the time its binding limit sets."""
        waypoints = np.array([np.zeros(7), np.r_[2.0, np.zeros(6)]])
        trajectory = time_parameterize_path(waypoints, np.ones(7),
                                            100 * np.ones(7),
                                            1e4 * np.ones(7))
        self.assertAlmostEqual(trajectory.duration, 1.875 * 2.0)
        self.assertAlmostEqual(
            np.max(np.abs(trajectory.velocity(trajectory.duration / 2))),
            1.0)

    def test_unreachable_first_pose_is_reported(self):
        """A pose 2 m away fails as an IK failure that says so."""
        plan = plan_transit(self.model, self.collision_model,
                            np.array(FR3_Q_READY),
                            RigidTransform(DOWN, [2.0, 0.0, 0.3]), 0.085)
        self.assertFalse(plan.success)
        self.assertTrue(plan.reason.startswith(
            "IK failure: no collision-free configuration for the first "
            "pose"), plan.reason)
        self.assertIn("unreachable", plan.reason)

    def test_first_pose_inside_an_obstacle_is_reported(self):
        """A reachable pose inside a box fails, naming the collision."""
        self.collision_model.set_obstacle_boxes([POST])
        plan = plan_transit(self.model, self.collision_model, swing(-1.2),
                            RigidTransform(DOWN, [0.31, 0.0, 0.3]), 0.085)
        self.assertFalse(plan.success)
        self.assertTrue(plan.reason.startswith(FailureKind.IK), plan.reason)
        self.assertIn("all in collision", plan.reason)
        self.assertIn("an obstacle box", plan.reason)

    def test_planner_out_of_time_is_reported(self):
        """RRTConnect without time says planning failed after N s."""
        self.collision_model.set_obstacle_boxes([POST])
        plan = plan_transit_to_configuration(
            self.model, self.collision_model, swing(-1.2), swing(1.2), 0.085,
            TransitConfig(planning_timeout=1e-6))
        self.assertFalse(plan.success)
        self.assertTrue(plan.reason.startswith(
            "transit planning failed after"), plan.reason)

    def test_start_outside_the_joint_limits_is_refused(self):
        """A start far beyond a joint limit fails as a joint limit."""
        q_start = np.array(FR3_Q_READY)
        q_start[3] = 0.2  # joint 4's upper limit is -0.15 rad
        plan = plan_transit_to_configuration(
            self.model, self.collision_model, q_start, swing(0.5), 0.085)
        self.assertFalse(plan.success)
        self.assertTrue(plan.reason.startswith("joint limit"), plan.reason)
        self.assertIn("fr3_joint4", plan.reason)


if __name__ == "__main__":
    unittest.main()
