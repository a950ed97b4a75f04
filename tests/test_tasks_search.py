"""Hidden-object search and drawer opening: the cabinet's drawers, the
predicates on hand-made states, and a drawer pulled open in simulation."""

import unittest

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.base import BLOCK_SIZE
from test_tasks_scenarios import build, hold_arm


def set_drawer(plant, plant_context, drawer, opening):
    q = plant.GetPositions(plant_context).copy()
    q[plant.GetJointByName(f"{drawer}_slide").position_start()] = opening
    plant.SetPositions(plant_context, q)


class TestSearchPredicate(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.task = get_task("search")
        cls.station, cls.plant, _, _ = build(cls.task)

    def setUp(self):
        self.context = self.station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)

    def start(self, seed):
        self.task.apply_initial_poses(self.plant, self.plant_context, seed)
        return self.task.hidden_drawer(seed)

    def progress(self):
        return self.task.progress(self.plant, self.plant_context)

    def place_block(self, p):
        self.plant.SetFreeBodyPose(self.plant_context,
                                   self.plant.GetBodyByName("block_blue"),
                                   RigidTransform(p))

    def test_hidden_drawer_is_seeded(self):
        """The seed picks the drawer; both occur; the block starts inside
        the chosen drawer, closed, and nothing is found yet."""
        seen = set()
        for seed in range(8):
            drawer = self.start(seed)
            seen.add(drawer)
            result = self.progress()
            self.assertEqual(result.details["in_drawer"], drawer)
            self.assertEqual(result.progress, 0.0)
        self.assertEqual(seen, {"drawer_left", "drawer_right"})

    def test_opening_the_right_drawer_is_half_way(self):
        """Opening the drawer that hides the block (0.10 m) is progress
        0.5; opening the other one is not."""
        drawer = self.start(0)
        other = ({"drawer_left", "drawer_right"} - {drawer}).pop()
        set_drawer(self.plant, self.plant_context, other, 0.13)
        self.assertEqual(self.progress().progress, 0.0)
        set_drawer(self.plant, self.plant_context, drawer, 0.10)
        result = self.progress()
        self.assertEqual(result.progress, 0.5)
        self.assertFalse(result.success)

    def test_block_on_top_of_the_cabinet_is_success(self):
        """The block resting on the cabinet's top (z 0.10) is success; on
        the table it is found but not placed; beyond the top's edge or in
        the air it is not placed."""
        self.start(1)
        self.place_block([0.42, 0.05, 0.10 + BLOCK_SIZE / 2])
        result = self.progress()
        self.assertTrue(result.success)
        self.assertEqual(result.progress, 1.0)
        self.place_block([0.30, -0.25, BLOCK_SIZE / 2])
        result = self.progress()
        self.assertFalse(result.success)
        self.assertEqual(result.progress, 0.5)
        for p in ([0.54, 0.0, 0.10 + BLOCK_SIZE / 2],
                  [0.42, 0.0, 0.10 + BLOCK_SIZE / 2 + 0.03]):
            self.place_block(p)
            self.assertFalse(self.progress().details["placed"])

    def test_oracle_plans(self):
        """With the seed: open the hiding drawer, then place the block on
        the cabinet; without: open every drawer first."""
        for seed in range(4):
            plan = self.task.oracle_plan(seed)
            self.assertEqual([(a.verb, a.object) for a in plan],
                             [("open", self.task.hidden_drawer(seed)),
                              ("pick_place", "block_blue")])
            self.assertEqual((plan[1].target, plan[1].relation),
                             ("cabinet", "on"))
        plan = self.task.oracle_plan()
        self.assertEqual([a.object for a in plan],
                         ["drawer_left", "drawer_right", "block_blue"])
        self.assertEqual(plan[0].text, "open the left drawer")


class TestDrawersInSimulation(unittest.TestCase):
    def test_pulled_drawer_carries_the_block_out(self):
        """An 8 N pull on the hiding drawer's slide opens it to its
        0.13 m stop within 0.5 s, the block rides along and is then out
        from under the cabinet's top (front at x 0.51): progress 0.5."""
        task = get_task("search")
        station, plant, simulator, plant_context = build(task)
        task.apply_initial_poses(plant, plant_context, 2)
        drawer = task.hidden_drawer(2)
        hold_arm(station, plant, simulator, plant_context)
        joint = plant.GetJointByName(f"{drawer}_slide")
        force = np.zeros(plant.num_velocities())
        force[joint.velocity_start()] = 8.0
        plant.get_applied_generalized_force_input_port().FixValue(
            plant_context, force)
        simulator.AdvanceTo(0.6)
        self.assertAlmostEqual(joint.GetOnePosition(plant_context), 0.13,
                               delta=1e-3)
        X_WB = plant.EvalBodyPoseInWorld(plant_context,
                                         plant.GetBodyByName("block_blue"))
        self.assertGreater(X_WB.translation()[0] - BLOCK_SIZE / 2, 0.51)
        result = task.progress(plant, plant_context)
        self.assertEqual(result.details["in_drawer"], drawer)
        self.assertEqual(result.progress, 0.5)

    def test_closed_drawers_clear_the_cabinet(self):
        """Closed and fully open, drawers touch neither the cabinet nor
        each other (their slides carry them, not contact)."""
        task = get_task("open_drawer")
        station, plant, _, plant_context = build(task)
        query_port = plant.get_geometry_query_input_port()
        inspector = query_port.Eval(plant_context).inspector()
        for opening in (0.0, 0.13):
            for drawer in ("drawer_left", "drawer_right"):
                set_drawer(plant, plant_context, drawer, opening)
            pairs = query_port.Eval(plant_context).ComputePointPairPenetration()
            names = {tuple(sorted(
                plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name()
                for g in (p.id_A, p.id_B))) for p in pairs}
            self.assertFalse({n for n in names if "drawer_left" in n
                              or "drawer_right" in n}, opening)


class TestOpenDrawerPredicate(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.task = get_task("open_drawer")
        cls.station, cls.plant, _, _ = build(cls.task)

    def test_opening_fraction(self):
        """Open by 0.08 m or more is success; progress is the opening over
        0.08 m; the left drawer does not count."""
        context = self.station.CreateDefaultContext()
        plant_context = self.plant.GetMyContextFromRoot(context)
        self.task.apply_initial_poses(self.plant, plant_context, 0)
        for left, right, success, progress in ((0.13, 0.0, False, 0.0),
                                               (0.0, 0.04, False, 0.5),
                                               (0.0, 0.09, True, 1.0)):
            set_drawer(self.plant, plant_context, "drawer_left", left)
            set_drawer(self.plant, plant_context, "drawer_right", right)
            result = self.task.progress(self.plant, plant_context)
            self.assertEqual(result.success, success)
            self.assertAlmostEqual(result.progress, progress)

    def test_drawers_start_ajar_by_at_most_1_cm(self):
        """The seed sets both drawers ajar by 0..1 cm."""
        for seed in range(5):
            openings = self.task.initial_joint_positions(seed)
            self.assertEqual(set(openings), {"drawer_left_slide",
                                             "drawer_right_slide"})
            for value in openings.values():
                self.assertTrue(0.0 <= value <= 0.01)


if __name__ == "__main__":
    unittest.main()
