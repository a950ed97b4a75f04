"""Tests of the robot and scene models under models/ (package novaplan_models).

Numbers come from /work/shared/facts/hardware.md (FR3 kinematics, limits and
inertials; Robotiq 2F-85; RealSense D455) and tasks.md (2-inch blocks).
"""

import importlib.util
import itertools
from pathlib import Path
import sys
import unittest

import cv2
import numpy as np
from pydrake.geometry import GeometrySet, Mesh, Role
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    AddMultibodyPlantSceneGraph,
    MultibodyPlantConfig,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

try:
    from novaplan_drake.resources import configure_parser, models_dir
except ModuleNotFoundError:  # a checkout run without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from novaplan_drake.resources import configure_parser, models_dir

PACKAGE = "package://novaplan_models/"
FR3_URL = PACKAGE + "fr3/fr3.urdf"
GRIPPER_URL = PACKAGE + "robotiq_2f85/robotiq_2f85.urdf"
BLOCK_COLOURS = ("red", "green", "blue", "yellow", "orange", "purple")
BIN_COLOURS = ("red", "blue", "yellow")
ALL_MODEL_FILES = {
    "fr3/fr3.urdf": "fr3",
    "robotiq_2f85/robotiq_2f85.urdf": "robotiq_2f85",
    "d455/d455.urdf": "d455",
    "scene/camera_stand.sdf": "camera_stand",
    "scene/table.sdf": "table",
    **{f"scene/block_{c}.sdf": f"block_{c}" for c in BLOCK_COLOURS},
    **{f"scene/bin_{c}.sdf": f"bin_{c}" for c in BIN_COLOURS},
}

Q_READY = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
# franka_description joint_limits.yaml (hardware.md section 2).
URDF_LOWER = [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]
URDF_UPPER = [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]
URDF_VELOCITY = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]
URDF_EFFORT = [87, 87, 87, 87, 12, 12, 12]
# A folded pose (found by sampling within the limits) that drives the wrist
# into the column: link1 and link7 penetrate by ~5 cm.
Q_FOLDED = np.array([-1.862, 1.676, 0.093, -2.707, 0.693, 3.63, 0.682])
# The station's weld of the gripper to the flange (the Franka Hand's rpy).
X_FLANGE_MOUNT = RigidTransform(RollPitchYaw(0, 0, -np.pi / 4), [0, 0, 0])

# OpenCV hue classes (H in 0..179) a simple HSV segmenter would use.
HUE_CLASSES = {
    "red": [(0, 8), (172, 179)],
    "orange": [(9, 20)],
    "yellow": [(22, 35)],
    "green": [(45, 80)],
    "blue": [(100, 125)],
    "purple": [(130, 155)],
}


def _load_author_module():
    """Imports models/author_models.py (a script, not a package module)."""
    path = models_dir() / "author_models.py"
    spec = importlib.util.spec_from_file_location("author_models", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


author_models = _load_author_module()


def _make_parser(plant):
    parser = Parser(plant)
    configure_parser(parser)
    # Unknown tags or attributes are errors, not warnings.
    parser.SetStrictParsing()
    return parser


class _Scene:
    """A plant + scene graph diagram with a default context."""

    def __init__(self, urls, time_step=0.0, welds=(), sap=False):
        builder = DiagramBuilder()
        if sap:
            config = MultibodyPlantConfig(
                time_step=time_step, discrete_contact_approximation="sap")
            self.plant, self.scene_graph = AddMultibodyPlant(config, builder)
        else:
            self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(
                builder, time_step)
        parser = _make_parser(self.plant)
        self.models = [m for url in urls for m in parser.AddModels(url=url)]
        for parent, child, X in welds:
            parent_frame = (self.plant.world_frame() if parent == "world"
                            else self.plant.GetFrameByName(parent))
            self.plant.WeldFrames(parent_frame,
                                  self.plant.GetFrameByName(child), X)
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.inspector = self.scene_graph.model_inspector()

    def query(self):
        sg_context = self.scene_graph.GetMyContextFromRoot(self.context)
        return self.scene_graph.get_query_output_port().Eval(sg_context)

    def body_name(self, geometry_id):
        frame_id = self.inspector.GetFrameId(geometry_id)
        return self.plant.GetBodyFromFrameId(frame_id).name()

    def proximity_geometries(self):
        all_ids = GeometrySet(self.inspector.GetAllGeometryIds())
        return sorted(self.inspector.GetGeometryIds(all_ids, Role.kProximity),
                      key=lambda g: g.get_value())

    def geometry(self, body_name, geometry_name):
        body = self.plant.GetBodyByName(body_name)
        frame_id = self.plant.GetBodyFrameIdOrThrow(body.index())
        return self.inspector.GetGeometryIdByName(
            frame_id, Role.kProximity, geometry_name)

    def penetrations(self):
        return sorted(
            tuple(sorted((self.body_name(p.id_A), self.body_name(p.id_B))))
            for p in self.query().ComputePointPairPenetration())


def _arm_scene(with_gripper=False, sap=False):
    urls = [FR3_URL] + ([GRIPPER_URL] if with_gripper else [])
    welds = [("world", "fr3_link0", RigidTransform())]
    if with_gripper:
        welds.append(("fr3_link8", "robotiq_mount", X_FLANGE_MOUNT))
    return _Scene(urls, time_step=1e-3 if sap else 0.0, welds=welds, sap=sap)


class TestParsing(unittest.TestCase):
    def test_every_model_parses_from_its_package_url(self):
        """Every model file parses strictly via package://novaplan_models and
        defines the contracted model and body names."""
        for relative, model_name in ALL_MODEL_FILES.items():
            with self.subTest(relative):
                scene = _Scene([PACKAGE + relative], time_step=1e-3, sap=True)
                names = [scene.plant.GetModelInstanceName(m)
                         for m in scene.models]
                self.assertEqual(names, [model_name])

    def test_referenced_meshes_and_textures_exist(self):
        """Every visual mesh the models reference exists, and so do the MTL
        files and textures the OBJs name."""
        scene = _Scene([PACKAGE + f for f in ALL_MODEL_FILES], 1e-3, sap=True)
        inspector = scene.inspector
        all_ids = GeometrySet(inspector.GetAllGeometryIds())
        meshes = {Path(inspector.GetShape(g).source().path())
                  for g in inspector.GetGeometryIds(all_ids, Role.kIllustration)
                  if isinstance(inspector.GetShape(g), Mesh)}
        self.assertEqual(len(meshes), 8 + 1 + len(BLOCK_COLOURS))
        for mesh in meshes:
            self.assertTrue(mesh.is_file(), mesh)
            lines = mesh.read_text().splitlines()
            (mtllib,) = [line.split()[1] for line in lines
                         if line.startswith("mtllib")]
            mtl = mesh.parent / mtllib
            self.assertTrue(mtl.is_file(), mtl)
            for line in mtl.read_text().splitlines():
                if line.startswith("map_Kd"):
                    self.assertTrue((mesh.parent / line.split()[1]).is_file())

    def test_contracted_names_exist(self):
        """The bodies, frames, joints and actuators the station uses exist."""
        scene = _Scene([PACKAGE + f for f in ALL_MODEL_FILES], 1e-3, sap=True)
        plant = scene.plant
        bodies = ([f"fr3_link{i}" for i in range(9)]
                  + ["robotiq_mount", "robotiq_base", "left_finger",
                     "right_finger", "robotiq_tcp", "d455_link",
                     "d455_color_optical", "d455_bottom_screw",
                     "camera_stand_base", "camera_stand_top", "table_top"]
                  + [f"block_{c}" for c in BLOCK_COLOURS]
                  + [f"bin_{c}" for c in BIN_COLOURS])
        for name in bodies:
            self.assertTrue(plant.HasBodyNamed(name), name)
        for name in ([f"fr3_joint{i}" for i in range(1, 9)]
                     + ["left_finger_joint", "right_finger_joint"]):
            self.assertTrue(plant.HasJointNamed(name), name)
        actuators = [plant.get_joint_actuator(i).name()
                     for i in plant.GetJointActuatorIndices()]
        self.assertEqual(actuators, [f"fr3_joint{i}_motor" for i in
                                     range(1, 8)] + ["left_finger_motor"])


class TestFr3(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scene = _arm_scene()
        cls.plant = cls.scene.plant

    def test_flange_pose_at_q_ready(self):
        """At q_ready the flange (fr3_link8) is at (0.3069, 0, 0.5903) within
        1 mm with its z axis pointing down (hardware.md section 1)."""
        plant, context = self.plant, self.scene.plant_context
        plant.SetPositions(context, Q_READY)
        X_WF = plant.CalcRelativeTransform(
            context, plant.world_frame(), plant.GetFrameByName("fr3_link8"))
        np.testing.assert_allclose(
            X_WF.translation(), [0.3069, 0, 0.5903], atol=1e-3)
        np.testing.assert_allclose(
            X_WF.rotation().matrix()[:, 2], [0, 0, -1], atol=1e-9)

    def test_limits_are_the_urdf_set(self):
        """Position, velocity and effort limits equal franka_description's
        URDF set; joint damping is 0.003."""
        plant = self.plant
        np.testing.assert_array_equal(plant.GetPositionLowerLimits(),
                                      URDF_LOWER)
        np.testing.assert_array_equal(plant.GetPositionUpperLimits(),
                                      URDF_UPPER)
        np.testing.assert_array_equal(plant.GetVelocityUpperLimits(),
                                      URDF_VELOCITY)
        np.testing.assert_array_equal(plant.GetVelocityLowerLimits(),
                                      -np.array(URDF_VELOCITY))
        for i in range(1, 8):
            joint = plant.GetJointByName(f"fr3_joint{i}")
            self.assertEqual(joint.default_damping_vector()[0], 0.003)

    def test_actuators_effort_and_reflected_inertia(self):
        """One actuator per joint with effort [87]*4 + [12]*3 and reflected
        inertia 0.195 (joints 1-4) / 0.074 (joints 5-7) from MM armature."""
        for i in range(1, 8):
            actuator = self.plant.GetJointActuatorByName(f"fr3_joint{i}_motor")
            self.assertEqual(actuator.joint().name(), f"fr3_joint{i}")
            self.assertEqual(actuator.effort_limit(), URDF_EFFORT[i - 1])
            expected = 0.195 if i <= 4 else 0.074
            self.assertAlmostEqual(actuator.default_reflected_inertia(),
                                   expected, delta=1e-9)

    def test_total_mass(self):
        """The eight links weigh 17.89 kg (hardware.md section 3)."""
        model = self.plant.GetModelInstanceByName("fr3")
        mass = sum(self.plant.get_body(b).default_mass()
                   for b in self.plant.GetBodyIndices(model))
        self.assertAlmostEqual(mass, 17.89, delta=0.01)

    def test_collision_filters(self):
        """Links at most two joints apart, and all wrist links 4..8, are
        filtered; farther pairs (e.g. link1-link7) are not."""
        scene = self.scene
        geometries = scene.proximity_geometries()
        filtered = {}
        for a, b in itertools.combinations(geometries, 2):
            i = int(scene.body_name(a)[-1])
            j = int(scene.body_name(b)[-1])
            if i != j:
                key = (min(i, j), max(i, j))
                filtered[key] = scene.inspector.CollisionFiltered(a, b)
        for (i, j), is_filtered in filtered.items():
            expected = j - i <= 2 or i >= 4
            self.assertEqual(is_filtered, expected, f"link{i}-link{j}")

    def test_no_self_collision_at_ready_and_zero(self):
        """The arm is collision free at q_ready and at zeros clamped to the
        limits."""
        plant, context = self.plant, self.scene.plant_context
        q_zero = np.clip(np.zeros(7), URDF_LOWER, URDF_UPPER)
        for q in (Q_READY, q_zero):
            plant.SetPositions(context, q)
            self.assertEqual(self.scene.penetrations(), [], q)

    def test_far_links_still_collide(self):
        """In a folded pose link1 and link7 report contact."""
        self.plant.SetPositions(self.scene.plant_context, Q_FOLDED)
        self.assertIn(("fr3_link1", "fr3_link7"), self.scene.penetrations())


class TestArmWithGripper(unittest.TestCase):
    def test_no_collision_with_gripper_at_ready_and_zero(self):
        """Arm + gripper welded as the station does are collision free at
        q_ready and at zeros clamped, without any station-level filter."""
        scene = _arm_scene(with_gripper=True)
        fr3 = scene.plant.GetModelInstanceByName("fr3")
        q_zero = np.clip(np.zeros(7), URDF_LOWER, URDF_UPPER)
        for q in (Q_READY, q_zero):
            scene.plant.SetPositions(scene.plant_context, fr3, q)
            self.assertEqual(scene.penetrations(), [], q)

    def test_gripper_clears_link7_capsule(self):
        """The gripper's collision geometry starts above the tip of
        fr3_link7's capsule (a rigid relation: true at every q)."""
        scene = _arm_scene(with_gripper=True)
        query = scene.query()
        gripper = {"robotiq_mount", "robotiq_base", "left_finger",
                   "right_finger"}
        distances = [
            query.ComputeSignedDistancePairClosestPoints(a, b).distance
            for a in scene.proximity_geometries()
            if scene.body_name(a) == "fr3_link7"
            for b in scene.proximity_geometries()
            if scene.body_name(b) in gripper]
        self.assertGreater(min(distances), 0.001)


    def test_arm_on_table_touches_only_through_link1(self):
        """Standing on the table, only fr3_link1's capsule (FD's, reaching
        0.06 below the base) touches table_top, so the station must filter
        fr3_link0/fr3_link1 against the surface the arm stands on."""
        scene = _Scene(
            [FR3_URL, GRIPPER_URL, PACKAGE + "scene/table.sdf"],
            welds=[("world", "fr3_link0", RigidTransform()),
                   ("world", "table_top", RigidTransform()),
                   ("fr3_link8", "robotiq_mount", X_FLANGE_MOUNT)])
        fr3 = scene.plant.GetModelInstanceByName("fr3")
        scene.plant.SetPositions(scene.plant_context, fr3, Q_READY)
        self.assertEqual(scene.penetrations(), [("fr3_link1", "table_top")])


class TestGripper(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.scene = _Scene(
            [GRIPPER_URL], time_step=1e-3, sap=True,
            welds=[("world", "robotiq_mount", RigidTransform())])
        cls.plant = cls.scene.plant

    def _pad_gap(self, q):
        """Distance between the pads' inner faces along the gripper y."""
        plant, scene = self.plant, self.scene
        plant.SetPositions(scene.plant_context, [q, q])
        query = scene.query()
        faces = {}
        for side, sign in (("left", -1), ("right", 1)):
            # The gripping face touches the inner side of the pad's four
            # contact spheres; its centre is the middle of theirs.
            points = []
            for corner in range(4):
                geometry = scene.geometry(
                    f"{side}_finger", f"robotiq_2f85::{side}_pad_{corner}")
                X_WG = query.GetPoseInWorld(geometry)
                radius = scene.inspector.GetShape(geometry).radius()
                points.append(X_WG.multiply([0, sign * radius, 0]))
            faces[side] = np.mean(points, axis=0)
        return faces["left"][1] - faces["right"][1], faces

    def test_mass(self):
        """Gripper with adapter weighs the datasheet's 0.925 kg."""
        model = self.plant.GetModelInstanceByName("robotiq_2f85")
        mass = sum(self.plant.get_body(b).default_mass()
                   for b in self.plant.GetBodyIndices(model))
        self.assertAlmostEqual(mass, 0.925, delta=0.005)

    def test_pad_gap_open_and_closed(self):
        """Pad inner faces are 0.085 apart at q=0, meet at q=0.0425, and lie
        at the TCP height; positive q closes."""
        gap_open, faces = self._pad_gap(0.0)
        self.assertAlmostEqual(gap_open, 0.085, delta=1e-9)
        for face in faces.values():
            self.assertAlmostEqual(face[2], 0.154, delta=1e-9)
        gap_closed, _ = self._pad_gap(0.0425)
        self.assertAlmostEqual(gap_closed, 0.0, delta=1e-9)
        joint = self.plant.GetJointByName("left_finger_joint")
        self.assertEqual(joint.position_lower_limits()[0], 0.0)
        self.assertEqual(joint.position_upper_limits()[0], 0.0425)

    def test_tcp_frame(self):
        """robotiq_tcp is 0.154 m from robotiq_mount along +z, axes aligned."""
        X_MT = self.plant.CalcRelativeTransform(
            self.scene.plant_context,
            self.plant.GetFrameByName("robotiq_mount"),
            self.plant.GetFrameByName("robotiq_tcp"))
        np.testing.assert_allclose(X_MT.translation(), [0, 0, 0.154],
                                   atol=1e-12)
        np.testing.assert_allclose(X_MT.rotation().matrix(), np.eye(3),
                                   atol=1e-12)

    def test_only_left_finger_is_actuated(self):
        """Only left_finger_joint has an actuator, limited to 235 N."""
        model = self.plant.GetModelInstanceByName("robotiq_2f85")
        actuators = [self.plant.get_joint_actuator(i)
                     for i in self.plant.GetJointActuatorIndices(model)]
        self.assertEqual([a.name() for a in actuators], ["left_finger_motor"])
        self.assertEqual(actuators[0].joint().name(), "left_finger_joint")
        self.assertEqual(actuators[0].effort_limit(), 235.0)

    def test_mimic_coupler_holds_fingers_together(self):
        """Under SAP the mimic coupler makes the right finger follow the
        left one while a closing force drives only the left finger."""
        self.assertEqual(self.plant.num_constraints(), 1)
        context = self.scene.diagram.CreateDefaultContext()
        plant_context = self.plant.GetMyContextFromRoot(context)
        self.plant.get_actuation_input_port().FixValue(plant_context, [5.0])
        simulator = Simulator(self.scene.diagram, context)
        simulator.AdvanceTo(0.02)
        left, right = self.plant.GetPositions(plant_context)
        self.assertGreater(left, 0.002)  # moving, positive = closing
        self.assertLess(left, 0.04)
        self.assertAlmostEqual(right, left, delta=1e-5)
        simulator.AdvanceTo(0.1)
        left, right = self.plant.GetPositions(plant_context)
        self.assertAlmostEqual(left, 0.0425, delta=1e-4)  # at the stop
        self.assertAlmostEqual(right, left, delta=1e-5)

    def test_pads_hold_a_block(self):
        """Pointing down and closed on a block with the datasheet's minimum
        grip force (20 N), the pads hold it: it slides < 2 mm in 1 s."""
        X_WM = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.3])
        scene = _Scene([GRIPPER_URL, PACKAGE + "scene/block_red.sdf"],
                       time_step=1e-3, sap=True,
                       welds=[("world", "robotiq_mount", X_WM)])
        plant, context = scene.plant, scene.plant_context
        block = plant.GetBodyByName("block_red")
        p_WTcp = [0, 0, 0.3 - 0.154]
        plant.SetFreeBodyPose(context, block, RigidTransform(p_WTcp))
        gripper = plant.GetModelInstanceByName("robotiq_2f85")
        plant.get_actuation_input_port(gripper).FixValue(context, [20.0])
        Simulator(scene.diagram, scene.context).AdvanceTo(1.0)
        p_WB = plant.EvalBodyPoseInWorld(context, block).translation()
        self.assertLess(np.linalg.norm(p_WB - p_WTcp), 2e-3)
        left, right = plant.GetPositions(context, gripper)
        # Squeezed: the pad gap is a little under the block's 0.0508.
        self.assertAlmostEqual(0.085 - 2 * left, 0.0508, delta=1e-3)
        self.assertAlmostEqual(right, left, delta=1e-5)

    def test_pad_friction(self):
        """Pads carry mu 0.7 static / 0.6 dynamic, on each of the four
        contact spheres of a pad."""
        for side in ("left", "right"):
            for corner in range(4):
                geometry = self.scene.geometry(
                    f"{side}_finger", f"robotiq_2f85::{side}_pad_{corner}")
                props = self.scene.inspector.GetProximityProperties(geometry)
                friction = props.GetProperty("material", "coulomb_friction")
                self.assertEqual(friction.static_friction(), 0.7)
                self.assertEqual(friction.dynamic_friction(), 0.6)


class TestCameraAndStand(unittest.TestCase):
    def test_d455_frames(self):
        """The colour optical frame is 0.059 right of d455_link with z
        forward, x right, y down; the case bottom is the screw frame."""
        scene = _Scene([PACKAGE + "d455/d455.urdf"])
        plant, context = scene.plant, scene.plant_context
        X_LO = plant.CalcRelativeTransform(
            context, plant.GetFrameByName("d455_link"),
            plant.GetFrameByName("d455_color_optical"))
        np.testing.assert_allclose(X_LO.translation(), [0, -0.059, 0])
        R = X_LO.rotation().matrix()
        np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # z fwd
        np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # x right
        np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # y down
        X_SL = plant.CalcRelativeTransform(
            context, plant.GetFrameByName("d455_bottom_screw"),
            plant.GetFrameByName("d455_link"))
        np.testing.assert_allclose(X_SL.translation(), [0.01125, 0.0475,
                                                        0.0145])
        self.assertAlmostEqual(
            plant.GetBodyByName("d455_link").default_mass(), 0.072)

    def test_stand_top_height(self):
        """camera_stand_top is 1.2 m above the stand's base frame."""
        scene = _Scene([PACKAGE + "scene/camera_stand.sdf"],
                       welds=[("world", "camera_stand_base",
                               RigidTransform())])
        X_BT = scene.plant.CalcRelativeTransform(
            scene.plant_context,
            scene.plant.GetFrameByName("camera_stand_base"),
            scene.plant.GetFrameByName("camera_stand_top"))
        np.testing.assert_allclose(X_BT.translation(), [0, 0, 1.2])


class TestTableAndBlocks(unittest.TestCase):
    def test_table_top_surface_at_zero(self):
        """The table's top collision box is 1.4 x 1.0 x 0.04 with its top
        face at z = 0 of the model frame, friction 0.6."""
        scene = _Scene([PACKAGE + "scene/table.sdf"],
                       welds=[("world", "table_top", RigidTransform())])
        geometry = scene.geometry("table_top", "table::top_collision")
        box = scene.inspector.GetShape(geometry)
        self.assertEqual((box.width(), box.depth(), box.height()),
                         (1.4, 1.0, 0.04))
        X_WG = scene.query().GetPoseInWorld(geometry)
        self.assertAlmostEqual(X_WG.translation()[2] + box.height() / 2, 0.0)
        props = scene.inspector.GetProximityProperties(geometry)
        friction = props.GetProperty("material", "coulomb_friction")
        self.assertEqual(friction.dynamic_friction(), 0.6)

    def test_block_mass_inertia_and_names(self):
        """Each block is one body named like its model: 0.08 kg, solid-cube
        inertia about its centre, a 0.0508 m collision box."""
        for colour in BLOCK_COLOURS:
            with self.subTest(colour):
                scene = _Scene([PACKAGE + f"scene/block_{colour}.sdf"])
                name = f"block_{colour}"
                body = scene.plant.GetBodyByName(name)
                self.assertEqual(scene.plant.GetModelInstanceName(
                    body.model_instance()), name)
                self.assertEqual(body.default_mass(), 0.08)
                spatial = body.default_spatial_inertia()
                np.testing.assert_allclose(spatial.get_com(), 0, atol=1e-15)
                np.testing.assert_allclose(
                    spatial.CalcRotationalInertia().CopyToFullMatrix3(),
                    np.eye(3) * 0.08 * 0.0508**2 / 6, rtol=1e-6)
                box = scene.inspector.GetShape(
                    scene.geometry(name, f"{name}::collision"))
                self.assertEqual(box.width(), 0.0508)

    def _rest_blocks(self, sdf_texts):
        """Drops the blocks 1 mm above the table (SAP, 1 ms) and returns, per
        block after 1 s, (height error, rotation in degrees)."""
        builder = DiagramBuilder()
        config = MultibodyPlantConfig(time_step=1e-3,
                                      discrete_contact_approximation="sap")
        plant, _ = AddMultibodyPlant(config, builder)
        parser = _make_parser(plant)
        parser.AddModels(url=PACKAGE + "scene/table.sdf")
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table_top"))
        bodies = []
        for text in sdf_texts:
            model, = parser.AddModelsFromString(text, "sdf")
            name = plant.GetModelInstanceName(model)
            bodies.append(plant.GetBodyByName(name))
        plant.Finalize()
        diagram = builder.Build()
        simulator = Simulator(diagram)
        context = plant.GetMyContextFromRoot(simulator.get_mutable_context())
        start = {}
        for i, body in enumerate(bodies):
            # Apart on the table, with a small tilt and spin to perturb them.
            X = RigidTransform(RollPitchYaw(np.radians(0.5), 0, 0.3 * i),
                               [-0.45 + 0.15 * i, 0.1, 0.0254 + 0.001])
            plant.SetFreeBodyPose(context, body, X)
            start[body.name()] = X
        simulator.AdvanceTo(1.0)
        results = {}
        for body in bodies:
            X = plant.EvalBodyPoseInWorld(context, body)
            R = start[body.name()].rotation().inverse() @ X.rotation()
            angle = np.degrees(R.ToAngleAxis().angle())
            tilt = np.degrees(np.arccos(np.clip(
                X.rotation().matrix()[2, 2], -1, 1)))
            results[body.name()] = (X.translation()[2] - 0.0254, angle, tilt)
        return results

    def test_blocks_rest_on_table(self):
        """Every block dropped from 1 mm stays within 1 mm of its resting
        height (0.0254) and rotates less than 1 degree in 1 s."""
        texts = [(models_dir() / f"scene/block_{c}.sdf").read_text()
                 for c in BLOCK_COLOURS]
        for name, (dz, angle, _) in self._rest_blocks(texts).items():
            with self.subTest(name):
                self.assertLess(abs(dz), 1e-3)
                self.assertLess(angle, 1.0)

    def test_corner_spheres_help_resting(self):
        """The corner spheres rest the cube on four points: less sag and
        less residual tilt than the bare box's single contact point."""
        with_corners = self._rest_blocks(
            [author_models.block_sdf("red", corner_spheres=True)])
        without = self._rest_blocks(
            [author_models.block_sdf("red", corner_spheres=False)])
        dz_with, _, tilt_with = with_corners["block_red"]
        dz_without, _, tilt_without = without["block_red"]
        self.assertLess(abs(dz_with), abs(dz_without))
        self.assertLessEqual(tilt_with, tilt_without)
        self.assertLess(abs(dz_with), 2e-5)

    def test_bins(self):
        """Each bin is one body named like its model, 0.2 kg, with its
        floor's top face 5 mm above the model origin."""
        for colour in BIN_COLOURS:
            with self.subTest(colour):
                scene = _Scene([PACKAGE + f"scene/bin_{colour}.sdf"],
                               welds=[("world", f"bin_{colour}",
                                       RigidTransform())])
                body = scene.plant.GetBodyByName(f"bin_{colour}")
                self.assertAlmostEqual(body.default_mass(), 0.2)
                floor = scene.geometry(f"bin_{colour}",
                                       f"bin_{colour}::floor_collision")
                top = (scene.query().GetPoseInWorld(floor).translation()[2]
                       + scene.inspector.GetShape(floor).height() / 2)
                self.assertAlmostEqual(top, 0.005)


class TestTextures(unittest.TestCase):
    def test_block_textures_stay_in_their_hue_class(self):
        """Over 90% of each block texture's pixels are in the colour's OpenCV
        hue class with S >= 100 and V >= 60."""
        for colour in BLOCK_COLOURS:
            with self.subTest(colour):
                path = models_dir() / f"scene/meshes/block_{colour}.png"
                bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
                hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
                hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
                in_hue = np.zeros(hue.shape, bool)
                for low, high in HUE_CLASSES[colour]:
                    in_hue |= (hue >= low) & (hue <= high)
                fraction = np.mean(in_hue & (sat >= 100) & (val >= 60))
                self.assertGreater(fraction, 0.9)

    def test_block_faces_have_trackable_corners(self):
        """Every 256x256 face of every block texture has at least 50
        Shi-Tomasi corners, and no two faces are identical."""
        tile = author_models.BLOCK_TILE
        for colour in BLOCK_COLOURS:
            path = models_dir() / f"scene/meshes/block_{colour}.png"
            gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            self.assertEqual(gray.shape, (2 * tile, 3 * tile))
            faces = [gray[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile]
                     for r in range(2) for c in range(3)]
            for index, face in enumerate(faces):
                with self.subTest(colour=colour, face=index):
                    corners = cv2.goodFeaturesToTrack(
                        face, maxCorners=500, qualityLevel=0.01,
                        minDistance=5)
                    self.assertGreaterEqual(len(corners), 50)
            for a, b in itertools.combinations(faces, 2):
                self.assertFalse(np.array_equal(a, b))


class TestAuthorScript(unittest.TestCase):
    def test_deterministic_and_up_to_date(self):
        """Generating a block and the FR3 link7 mesh twice gives identical
        bytes, equal to the committed files."""
        am = author_models
        pieces = {
            "scene/meshes/block_red.png":
                lambda: am.png_bytes(am.block_texture("red")),
            "scene/meshes/block_red.obj":
                lambda: am.block_mesh("red").obj_text(
                    "block_red.mtl", "block_red").encode(),
            "scene/block_red.sdf": lambda: am.block_sdf("red").encode(),
            "fr3/meshes/fr3_link7.obj":
                lambda: am.fr3_link_meshes()[7].obj_text(
                    "fr3.mtl", "fr3_link7").encode(),
        }
        for relative, make in pieces.items():
            with self.subTest(relative):
                first, second = make(), make()
                self.assertEqual(first, second)
                self.assertEqual(first,
                                 (models_dir() / relative).read_bytes())

    def test_meshes_are_small(self):
        """Each generated mesh stays under 5000 faces and models/ under 5 MB."""
        for path in models_dir().glob("**/meshes/*.obj"):
            faces = sum(1 for line in path.read_text().splitlines()
                        if line.startswith("f "))
            self.assertLess(faces, 5000, path.name)
        total = sum(p.stat().st_size for p in models_dir().glob("**/*")
                    if p.is_file())
        self.assertLess(total, 5e6)


# The task models of issue 7: file -> (mass, whether a free object).
TASK_MODELS = {
    "slot_yellow": 0.3, "cabinet": 3.0, "drawer_left": 0.4,
    "drawer_right": 0.4, "peg_yellow": 0.08, "peg_blue": 0.08,
    "peg_green": 0.08, "board_red": 2.0, "box_purple": 0.5,
    "mug_red": 0.3, "rack_blue": 1.5, "cup_green": 0.15,
    "saucer_yellow": 0.25, "can_blue": 0.4, "plant": 1.2,
}
# Textured task models and the hue class of their speckle texture.
TASK_TEXTURES = {"drawer_left": "purple", "drawer_right": "green",
                 "peg_yellow": "yellow", "peg_blue": "blue",
                 "peg_green": "green", "mug_red": "red",
                 "cup_green": "green", "can_blue": "blue"}


class TestTaskModels(unittest.TestCase):
    def test_task_models_parse_and_are_named(self):
        """Each task model parses strictly into one model instance and one
        body named like its file, with its mass, a physically valid
        inertia, collision geometry and no actuators."""
        for name, mass in TASK_MODELS.items():
            with self.subTest(name):
                scene = _Scene([PACKAGE + f"scene/{name}.sdf"], 1e-3,
                               sap=True)
                plant = scene.plant
                self.assertEqual([plant.GetModelInstanceName(m)
                                  for m in scene.models], [name])
                (index,) = plant.GetBodyIndices(scene.models[0])
                body = plant.get_body(index)
                self.assertEqual(body.name(), name)
                self.assertAlmostEqual(body.default_mass(), mass)
                self.assertTrue(
                    body.default_spatial_inertia().IsPhysicallyValid())
                self.assertTrue(plant.GetCollisionGeometriesForBody(body))
                self.assertEqual(plant.num_actuators(), 0)

    def test_task_meshes_and_textures_exist(self):
        """The task models' visual meshes exist with their MTL and PNG."""
        urls = [PACKAGE + f"scene/{name}.sdf" for name in TASK_MODELS]
        scene = _Scene(urls, 1e-3, sap=True)
        inspector = scene.inspector
        all_ids = GeometrySet(inspector.GetAllGeometryIds())
        meshes = {Path(inspector.GetShape(g).source().path())
                  for g in inspector.GetGeometryIds(all_ids, Role.kIllustration)
                  if isinstance(inspector.GetShape(g), Mesh)}
        self.assertEqual({m.stem for m in meshes}, set(TASK_TEXTURES))
        for mesh in meshes:
            self.assertTrue((mesh.parent / f"{mesh.stem}.mtl").is_file())
            self.assertTrue((mesh.parent / f"{mesh.stem}.png").is_file())

    def test_task_models_generated_and_up_to_date(self):
        """Generating the task models twice gives the same bytes, equal to
        the committed files; the older models' generation is unchanged."""
        first = author_models.task_model_files()
        self.assertEqual(first, author_models.task_model_files())
        for relative, data in first.items():
            with self.subTest(relative):
                self.assertEqual(data, (models_dir() / relative).read_bytes())
        everything = author_models.generate_files()
        self.assertLessEqual(set(first), set(everything))
        self.assertEqual(len(everything), 39 + len(first))

    def test_task_textures_in_hue_class_with_corners(self):
        """Each speckle texture is over 90% in its colour's hue class and
        has at least 50 Shi-Tomasi corners."""
        for name, colour in TASK_TEXTURES.items():
            with self.subTest(name):
                path = models_dir() / f"scene/meshes/{name}.png"
                bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
                hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
                in_hue = np.zeros(hsv.shape[:2], bool)
                for low, high in HUE_CLASSES[colour]:
                    in_hue |= (hsv[..., 0] >= low) & (hsv[..., 0] <= high)
                fraction = np.mean(in_hue & (hsv[..., 1] >= 100)
                                   & (hsv[..., 2] >= 60))
                self.assertGreater(fraction, 0.9)
                gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
                corners = cv2.goodFeaturesToTrack(gray, 500, 0.01, 5)
                self.assertGreaterEqual(len(corners), 50)

    def test_drawer_slides(self):
        """Each drawer slides along world +x on a prismatic joint to the
        world, 0 .. 0.13 m, damped 5 N s/m, closed flush with the
        cabinet's front (x 0.51)."""
        for side, y in (("left", 0.0875), ("right", -0.0875)):
            with self.subTest(side):
                scene = _Scene([PACKAGE + f"scene/drawer_{side}.sdf"], 1e-3,
                               sap=True)
                joint = scene.plant.GetJointByName(f"drawer_{side}_slide")
                self.assertEqual(joint.type_name(), "prismatic")
                np.testing.assert_array_equal(joint.translation_axis(),
                                              [1, 0, 0])
                self.assertEqual(joint.position_lower_limits()[0], 0.0)
                self.assertEqual(joint.position_upper_limits()[0], 0.13)
                self.assertEqual(joint.default_damping_vector()[0], 5.0)
                X_WD = scene.plant.EvalBodyPoseInWorld(
                    scene.plant_context,
                    scene.plant.GetBodyByName(f"drawer_{side}"))
                np.testing.assert_allclose(X_WD.translation(),
                                           [0.51, y, 0.0])

    def test_board_holes_are_exact(self):
        """Inside each hole polygon (0.2 mm from its walls) is free of the
        board's geometry; 0.2 mm outside its walls is solid, up to the
        top face (0.035)."""
        am = author_models
        scene = _Scene([PACKAGE + "scene/board_red.sdf"],
                       welds=[("world", "board_red", RigidTransform())])
        query = scene.query()
        for peg, (sides, y) in am.BOARD_HOLES.items():
            apothem = am.PEGS[peg][2] + am.PEG_CLEARANCE
            for inset, solid in ((-0.0002, False), (0.0002, True)):
                polygon = am.regular_polygon(sides, apothem + inset)
                # Edge midpoints and vertices of the shifted polygon.
                points = np.vstack([polygon, 0.5 * (
                    polygon + np.roll(polygon, 1, axis=0))])
                for x, py in points:
                    for z in (0.006, 0.02, 0.034):
                        distances = [d.distance for d in
                                     query.ComputeSignedDistanceToPoint(
                                         [x, py + y, z], 0.01)]
                        inside = bool(distances) and min(distances) < 0
                        self.assertEqual(inside, solid, (peg, x, py, z))

    def test_pegs_fit_only_their_own_holes(self):
        """At some yaw each peg's profile fits inside its own hole with
        0.75 mm to spare (0.66 mm for the round peg, a 32-gon whose
        corners reach past its 40 mm across the flats); no yaw fits it into
        another peg's hole."""
        am = author_models

        def fits(peg, hole_peg):
            sides, _ = am.BOARD_HOLES[hole_peg]
            apothem = am.PEGS[hole_peg][2] + am.PEG_CLEARANCE
            normals = [np.array([np.cos(a), np.sin(a)]) for a in
                       2 * np.pi * np.arange(sides) / sides]
            best = -np.inf
            for yaw in np.radians(np.arange(0, 120, 0.5)):
                c, s = np.cos(yaw), np.sin(yaw)
                vertices = am.peg_polygon(peg) @ np.array([[c, s], [-s, c]])
                reach = max(max(vertices @ n) for n in normals)
                best = max(best, apothem - reach)
            return best

        for peg in am.PEGS:
            for hole in am.PEGS:
                margin = fits(peg, hole)
                if peg == hole:
                    self.assertGreater(margin, 0.00065, peg)
                else:
                    self.assertLess(margin, -0.0005, (peg, hole))


if __name__ == "__main__":
    unittest.main()
