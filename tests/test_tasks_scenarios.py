"""Every task's scenario: it builds, its seeded scene rests, its plan and
instruction name the scene's objects (the tasks of issue 7)."""

import json
import unittest

import numpy as np
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.analysis import Simulator

from novaplan_drake.backends.vlm.instructions import (
    AssemblyTask,
    SearchTask,
    SingleActionTask,
    SortTask,
    parse_instruction,
)
from novaplan_drake.station import MakeStation, station_plant
from novaplan_drake.tasks import get_task, task_names
from novaplan_drake.tasks.base import install_observer

NEW_TASKS = ("sorting", "search", "assembly", "assembly_jammed", "hang_mug",
             "insertion", "cup_saucer", "open_drawer", "water_plant")


def build(task):
    """The task's station without cameras, its plant and a simulator whose
    arm holds still (gravity-compensating torques) with the gripper open."""
    station = MakeStation(task.load_scenario("{cameras: {}}"))
    plant = station_plant(station)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyContextFromRoot(context)
    return station, plant, simulator, plant_context


def hold_arm(station, plant, simulator, plant_context):
    context = simulator.get_mutable_context()
    fr3 = plant.GetModelInstanceByName("fr3")
    tau = -plant.GetVelocitiesFromArray(
        fr3, plant.CalcGravityGeneralizedForces(plant_context))
    station.GetInputPort("fr3.actuation").FixValue(context, tau)
    station.GetInputPort("gripper.position").FixValue(context, [0.085])


def model_names(plant):
    return {plant.GetModelInstanceName(ModelInstanceIndex(i))
            for i in range(plant.num_model_instances())}


class TestRegistry(unittest.TestCase):
    def test_all_tasks_are_registered(self):
        """The registry has stacking and the nine tasks of issue 7."""
        self.assertEqual(set(task_names()), {"stacking", *NEW_TASKS})
        for name in NEW_TASKS:
            self.assertEqual(get_task(name).name, name)


class TestScenesRest(unittest.TestCase):
    def test_each_scene_builds_and_rests(self):
        """Each task's scenario builds with MakeStation; its seeded objects
        start apart (no penetration over 1 mm), move less than 1 mm and
        1 degree in 1 s of simulation, and the task is not yet done."""
        for name in NEW_TASKS:
            with self.subTest(name):
                task = get_task(name)
                station, plant, simulator, plant_context = build(task)
                task.apply_initial_poses(plant, plant_context, seed=5)
                hold_arm(station, plant, simulator, plant_context)
                install_observer(simulator, task, plant)
                query = plant.get_geometry_query_input_port().Eval(
                    plant_context)
                depths = [p.depth for p in query.ComputePointPairPenetration()]
                self.assertLess(max(depths, default=0.0), 1e-3)
                names = list(task.initial_poses(5))
                start = {n: plant.EvalBodyPoseInWorld(
                    plant_context, plant.GetBodyByName(n)) for n in names}
                simulator.AdvanceTo(1.0)
                for n in names:
                    X = plant.EvalBodyPoseInWorld(plant_context,
                                                  plant.GetBodyByName(n))
                    moved = np.linalg.norm(X.translation()
                                           - start[n].translation())
                    turned = (start[n].rotation().inverse()
                              @ X.rotation()).ToAngleAxis().angle()
                    self.assertLess(moved, 1e-3, n)
                    self.assertLess(np.degrees(turned), 1.0, n)
                result = task.progress(plant, plant_context)
                self.assertFalse(result.success)
                self.assertLess(result.progress, 0.2)
                # The runner writes the details into its JSON lines.
                json.dumps({"success": result.success,
                            "progress": result.progress, **result.details})


class TestSeedsAndPlans(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.objects = {}
        for name in NEW_TASKS:
            task = get_task(name)
            cls.objects[name] = model_names(station_plant(MakeStation(
                task.load_scenario("{cameras: {}}"))))

    def test_same_seed_same_scene(self):
        """Initial poses and joint positions are a function of the seed,
        and differ between seeds."""
        for name in NEW_TASKS:
            with self.subTest(name):
                task = get_task(name)
                a, b, c = (task.initial_poses(s) for s in (11, 11, 12))
                for key in a:
                    np.testing.assert_array_equal(a[key].GetAsMatrix4(),
                                                  b[key].GetAsMatrix4())
                self.assertFalse(all(np.allclose(
                    a[k].translation(), c[k].translation()) for k in a))
                self.assertEqual(task.initial_joint_positions(11),
                                 task.initial_joint_positions(11))

    def test_posed_bodies_are_scene_objects(self):
        """Every posed body and every joint set is in the scenario."""
        for name in NEW_TASKS:
            with self.subTest(name):
                task = get_task(name)
                for body in task.initial_poses(0):
                    self.assertIn(body, self.objects[name])
                for joint in task.initial_joint_positions(0):
                    self.assertIn(joint.removesuffix("_slide"),
                                  self.objects[name])

    def test_oracle_plans_name_scene_objects(self):
        """NovaFlow's decompositions move and target objects (model
        instances) of the task's own scene."""
        for name in NEW_TASKS:
            with self.subTest(name):
                task = get_task(name)
                for seed in (None, 0, 1):
                    plan = task.oracle_plan(seed)
                    self.assertGreater(len(plan), 0)
                    for action in plan:
                        self.assertIn(action.track_object,
                                      self.objects[name])
                        self.assertEqual(action.object, action.track_object)
                        if action.target:
                            self.assertIn(action.target, self.objects[name])

    def test_instructions_parse_with_the_embedded_grammar(self):
        """The instructions are in the embedded VLM's grammar
        (backends/vlm/instructions.py) and parse to the task's objects."""
        sort = parse_instruction(get_task("sorting").instruction)
        self.assertIsInstance(sort, SortTask)
        search = parse_instruction(get_task("search").instruction)
        self.assertIsInstance(search, SearchTask)
        self.assertEqual((search.target, search.place_relation,
                          search.place_target), ("block_blue", "on",
                                                 "cabinet"))
        for name in ("assembly", "assembly_jammed"):
            task = get_task(name)
            parsed = parse_instruction(task.instruction)
            self.assertIsInstance(parsed, AssemblyTask)
            self.assertEqual(parsed.order, task.order)
            self.assertEqual(parsed.receptacle, "board_red")
        # N.B. "Open the right drawer." is a one-sub-goal sentence of
        # language.parse_action_text, but instructions.py's search parser
        # refuses any sentence that mentions a drawer; hang_mug's "hang"
        # and water_plant's "water" are not in either grammar yet.
        for name in ("insertion", "cup_saucer"):
            with self.subTest(name):
                task = get_task(name)
                parsed = parse_instruction(task.instruction,
                                           sorted(self.objects[name]))
                self.assertIsInstance(parsed, SingleActionTask)
                (oracle,) = task.oracle_plan()
                self.assertEqual(
                    (parsed.action.verb, parsed.action.track_object,
                     parsed.action.target, parsed.action.relation),
                    (oracle.verb, oracle.track_object, oracle.target,
                     oracle.relation))


class TestObserver(unittest.TestCase):
    def test_observer_calls_observe_at_its_period(self):
        """install_observer calls observe() about every observation_period
        of simulated time, and apply_initial_poses resets the record."""
        task = get_task("water_plant")
        calls = []
        task.observe = lambda plant, context, time: calls.append(time)
        station, plant, simulator, plant_context = build(task)
        task.apply_initial_poses(plant, plant_context, 0)
        hold_arm(station, plant, simulator, plant_context)
        install_observer(simulator, task, plant)
        simulator.AdvanceTo(0.5)
        self.assertGreaterEqual(len(calls), 10)
        self.assertLessEqual(len(calls), 12)
        np.testing.assert_allclose(np.diff(calls), 0.05, atol=2e-3)


if __name__ == "__main__":
    unittest.main()
