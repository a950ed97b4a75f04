"""FMB-like assembly and its recovery variant: the predicate on hand-made
states, the observed order, and insertion and jamming in simulation."""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from novaplan_drake.tasks import get_task
from novaplan_drake.tasks.assembly import BOARD_X_W, HOLE_IN_BOARD
from test_tasks_scenarios import build, hold_arm

ORDER = ("peg_yellow", "peg_blue", "peg_green")


class TestAssemblyPredicate(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.task = get_task("assembly")
        cls.station, cls.plant, _, _ = build(cls.task)

    def setUp(self):
        self.context = self.station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.task.apply_initial_poses(self.plant, self.plant_context, 4)

    def hole(self, peg):
        return self.plant.GetFrameByName(f"hole_{peg}").CalcPoseInWorld(
            self.plant_context)

    def insert(self, peg, hole=None, offset=(0, 0, 0), rpy=(0, 0, 0.3)):
        """Poses a peg in a hole (its own by default), in the hole frame."""
        X_WH = self.hole(hole or peg)
        self.plant.SetFreeBodyPose(
            self.plant_context, self.plant.GetBodyByName(peg),
            X_WH @ RigidTransform(RollPitchYaw(*rpy), offset))

    def progress(self):
        return self.task.progress(self.plant, self.plant_context)

    def test_hole_frames_match_the_weld(self):
        """The board's hole frames are where the task places jammed pegs."""
        for peg in ORDER:
            np.testing.assert_allclose(
                self.hole(peg).translation(),
                (BOARD_X_W @ RigidTransform(HOLE_IN_BOARD[peg])).translation(),
                atol=1e-12)

    def test_all_inserted_is_success(self):
        """All three pegs down in their own holes (small residual offsets)
        is success; the instruction's order is the task's."""
        for peg in ORDER:
            self.insert(peg, offset=(0.0008, -0.0005, 0.001))
        result = self.progress()
        self.assertTrue(result.success)
        self.assertEqual(result.progress, 1.0)
        self.assertEqual(self.task.order, ORDER)

    def test_progress_is_the_inserted_prefix(self):
        """Progress counts pegs from the first of the order: the first two
        give 2/3, the last two alone give 0."""
        self.insert("peg_yellow")
        self.insert("peg_blue")
        self.assertAlmostEqual(self.progress().progress, 2 / 3)
        self.setUp()
        self.insert("peg_blue")
        self.insert("peg_green")
        result = self.progress()
        self.assertEqual(result.progress, 0.0)
        self.assertEqual(result.details["inserted"], ["peg_blue",
                                                      "peg_green"])

    def test_not_inserted_states(self):
        """A peg 1 cm high, 4 mm off axis, tilted 8 degrees or in another
        peg's hole is not inserted."""
        for kwargs in ({"offset": (0, 0, 0.01)},
                       {"offset": (0.004, 0, 0)},
                       {"rpy": (np.radians(8), 0, 0)},
                       {"hole": "peg_blue"}):
            self.setUp()
            self.insert("peg_yellow", **kwargs)
            self.assertNotIn("peg_yellow",
                             self.progress().details["inserted"], kwargs)

    def test_observed_order(self):
        """With observations, inserting the blue peg before the yellow one
        breaks the order: all in, yet no success."""
        self.task.reset()
        self.insert("peg_blue")
        self.task.observe(self.plant, self.plant_context, 1.0)
        for peg in ORDER:
            self.insert(peg)
        self.task.observe(self.plant, self.plant_context, 2.0)
        result = self.progress()
        self.assertEqual(result.progress, 1.0)
        self.assertFalse(result.success)
        self.assertFalse(result.details["in_order"])
        self.task.reset()
        self.task.observe(self.plant, self.plant_context, 3.0)
        self.assertTrue(self.progress().success)

    def test_oracle_plan(self):
        """One insert per peg, into the board, in the order."""
        plan = self.task.oracle_plan()
        self.assertEqual([(a.verb, a.object, a.target, a.relation)
                          for a in plan],
                         [("insert", p, "board_red", "in") for p in ORDER])

    def test_free_pegs_start_upright_apart(self):
        """Free pegs stand on the table, 9 cm apart, off the board."""
        for seed in range(5):
            X = self.task.initial_poses(seed)
            points = [X[p].translation() for p in ORDER]
            for p in points:
                self.assertAlmostEqual(p[2], 0.0)
                self.assertLess(p[0], 0.49)
            for i in range(3):
                for j in range(i):
                    self.assertGreaterEqual(
                        np.linalg.norm(points[i][:2] - points[j][:2]),
                        0.09 - 1e-9)


class TestPegsInSimulation(unittest.TestCase):
    def run_scene(self, task_name, seed, pegs_over_holes=(), offset=0.0,
                  yaw=0.0, duration=1.0):
        """Holds pegs upright with their bottoms 5 mm into their holes (at
        an offset and yaw), lets go and simulates."""
        task = get_task(task_name)
        station, plant, simulator, plant_context = build(task)
        task.apply_initial_poses(plant, plant_context, seed)
        for peg in pegs_over_holes:
            X_WH = plant.GetFrameByName(f"hole_{peg}").CalcPoseInWorld(
                plant_context)
            plant.SetFreeBodyPose(
                plant_context, plant.GetBodyByName(peg),
                X_WH @ RigidTransform(RollPitchYaw(0, 0, yaw),
                                      [offset, 0, 0.025]))
        hold_arm(station, plant, simulator, plant_context)
        simulator.AdvanceTo(duration)
        return task, task.progress(plant, plant_context)

    def test_aligned_pegs_slide_in(self):
        """Released 0.5 mm off axis and 1 degree yawed, each peg slides
        down its hole: the assembly is complete."""
        _, result = self.run_scene("assembly", 0, ORDER, offset=0.0005,
                                   yaw=np.radians(1))
        self.assertTrue(result.success, result.details)

    def test_jammed_peg_stays_jammed(self):
        """The recovery variant's yellow peg starts wedged in its hole's
        mouth and is still not inserted after 1 s (on several seeds)."""
        for seed in (0, 7):
            with self.subTest(seed=seed):
                task = get_task("assembly_jammed")
                X = task.initial_poses(seed)["peg_yellow"]
                self.assertAlmostEqual(np.degrees(np.arccos(
                    X.rotation().matrix()[2, 2])), 18.07, delta=0.01)
                task, result = self.run_scene("assembly_jammed", seed)
                self.assertEqual(result.details["inserted"], [])
                self.assertEqual(result.progress, 0.0)

    def test_jammed_variant_differs_only_in_the_first_peg(self):
        """The recovery variant keeps the instruction and order."""
        plain, jammed = get_task("assembly"), get_task("assembly_jammed")
        self.assertEqual(plain.instruction, jammed.instruction)
        self.assertEqual(plain.order, jammed.order)
        self.assertEqual(jammed.jammed, ("peg_yellow",))


if __name__ == "__main__":
    unittest.main()
