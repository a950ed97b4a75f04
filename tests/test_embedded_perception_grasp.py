"""Tests of the antipodal grasp proposer for the 2F-85 on point clouds."""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from novaplan_drake.backends.embedded.grasp_proposer import (
    AntipodalGraspConfig, AntipodalGraspProposer, estimate_normals,
    voxel_downsample)
from novaplan_drake.backends.protocols import GraspProposer

BLOCK = 0.0508  # the 2-inch block
DOWN = np.array([0.0, 0.0, -1.0])


def box_cloud(size, spacing=0.002, centre=(0.0, 0.0, 0.0)):
    """Points on all six faces of an axis-aligned box (size: 3 or 1)."""
    size = np.broadcast_to(np.asarray(size, float), (3,))
    faces = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        a = np.arange(-size[others[0]] / 2, size[others[0]] / 2 + 1e-9,
                      spacing)
        b = np.arange(-size[others[1]] / 2, size[others[1]] / 2 + 1e-9,
                      spacing)
        a, b = (grid.ravel() for grid in np.meshgrid(a, b))
        for side in (-1.0, 1.0):
            face = np.zeros((a.size, 3))
            face[:, axis] = side * size[axis] / 2
            face[:, others[0]] = a
            face[:, others[1]] = b
            faces.append(face)
    return np.concatenate(faces) + np.asarray(centre)


def cylinder_cloud(radius, height, spacing=0.002):
    """An upright cylinder standing on z = 0: side and both caps."""
    angles = np.arange(0.0, 2 * np.pi, spacing / radius)
    heights = np.arange(0.0, height + 1e-9, spacing)
    a, h = (grid.ravel() for grid in np.meshgrid(angles, heights))
    side = np.column_stack([radius * np.cos(a), radius * np.sin(a), h])
    g = np.arange(-radius, radius + 1e-9, spacing)
    x, y = (grid.ravel() for grid in np.meshgrid(g, g))
    inside = x ** 2 + y ** 2 <= radius ** 2
    caps = [np.column_stack([x[inside], y[inside], np.full(inside.sum(), z)])
            for z in (0.0, height)]
    return np.concatenate([side] + caps)


def table_cloud(half_size=0.15, spacing=0.004):
    g = np.arange(-half_size, half_size + 1e-9, spacing)
    x, y = (grid.ravel() for grid in np.meshgrid(g, g))
    return np.column_stack([x, y, np.zeros_like(x)])


def gripper_corners_W(grasp, X_WO=RigidTransform()):
    """The corners of the gripper's boxes (fingers at the pre-grasp
    opening, palm and approach path) in the world, from the config."""
    config = AntipodalGraspConfig()
    opening = grasp.metadata["pregrasp_opening"]
    inner, outer = opening / 2, opening / 2 + config.finger_thickness_m
    x_half = config.pad_width_m / 2
    z_tip = config.fingertip_ahead_of_tcp_m
    z_palm = -config.palm_behind_tcp_m
    z_back = z_palm - config.approach_clearance_m
    palm_y = max(config.palm_half_width_y_m, outer)
    boxes = [((-x_half, inner, z_palm), (x_half, outer, z_tip)),
             ((-x_half, -outer, z_palm), (x_half, -inner, z_tip)),
             ((-config.palm_half_width_x_m, -palm_y, z_back),
              (config.palm_half_width_x_m, palm_y, z_palm))]
    corners = np.array([[(low[0], high[0])[i], (low[1], high[1])[j],
                         (low[2], high[2])[k]]
                        for low, high in boxes
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    X_WG = X_WO @ grasp.X_OG
    return X_WG.multiply(corners.T).T


def symmetric_rotation_angle(first, second):
    """The angle between two grasps' rotations, up to the half turn about
    the approach axis that maps a parallel gripper onto itself."""
    relative = (first.X_OG.rotation().inverse()
                @ second.X_OG.rotation()).matrix()
    angles = []
    for candidate in (relative, relative @ np.diag([-1.0, -1.0, 1.0])):
        cosine = np.clip((np.trace(candidate) - 1.0) / 2.0, -1.0, 1.0)
        angles.append(np.arccos(cosine))
    return min(angles)


class AntipodalGraspProposerTest(unittest.TestCase):

    @classmethod
    def setUpClass(cls):
        cls.block = box_cloud(BLOCK, centre=(0.0, 0.0, BLOCK / 2))
        cls.table = table_cloud()
        proposer = AntipodalGraspProposer()
        cls.block_grasps = proposer.propose_grasps(cls.block, max_grasps=50)
        cls.block_on_table_grasps = proposer.propose_grasps(
            cls.block, cls.table, max_grasps=50)

    def test_satisfies_the_protocol(self):
        """The proposer is a GraspProposer (runtime_checkable)."""
        self.assertIsInstance(AntipodalGraspProposer(), GraspProposer)

    def test_best_cube_grasp_is_top_down_across_two_faces(self):
        """On the 5.08 cm cube the best grasp closes to 0.0508 m along a
        face normal, approaches from the top, and sits at the centre."""
        for grasps in (self.block_grasps, self.block_on_table_grasps):
            best = grasps[0]
            R_OG = best.X_OG.rotation().matrix()
            self.assertAlmostEqual(best.opening, BLOCK, delta=0.0015)
            self.assertGreater(np.max(np.abs(R_OG[:, 1])), 0.99)
            self.assertGreater(R_OG[:, 2] @ DOWN, 0.99)
            p_OG = best.X_OG.translation()
            self.assertLess(np.linalg.norm(p_OG[:2]), 0.01)
            self.assertTrue(0.0 < p_OG[2] < BLOCK)
            self.assertAlmostEqual(best.metadata["pregrasp_opening"],
                                   best.opening + 0.01, delta=1e-9)

    def test_grasps_are_sorted_distinct_frames(self):
        """Scores are in [0, 1] and non-increasing, frames are
        right-handed with x = y cross z, and no two are near-duplicates."""
        grasps = self.block_grasps
        scores = [g.score for g in grasps]
        self.assertEqual(scores, sorted(scores, reverse=True))
        self.assertTrue(all(0.0 <= s <= 1.0 for s in scores))
        for grasp in grasps:
            R = grasp.X_OG.rotation().matrix()
            np.testing.assert_allclose(np.cross(R[:, 1], R[:, 2]), R[:, 0],
                                       atol=1e-9)
        # Non-maximum suppression: grasps within 1 cm of each other differ
        # by at least 20 deg, even allowing the gripper's half-turn
        # symmetry about its approach axis.
        for i, first in enumerate(grasps):
            for second in grasps[i + 1:]:
                distance = np.linalg.norm(first.X_OG.translation()
                                          - second.X_OG.translation())
                if distance < 0.01:
                    self.assertGreaterEqual(
                        symmetric_rotation_angle(first, second),
                        np.radians(20.0) - 1e-9)

    def test_table_collisions_are_rejected(self):
        """With the table cloud no grasp's fingers, palm or approach path
        reach below the table top; without it, some would. (The check is
        against the cloud's points, 4 mm apart: a thin finger may pass a
        fraction of a millimetre below the plane between them.)"""
        for grasp in self.block_on_table_grasps:
            self.assertGreaterEqual(gripper_corners_W(grasp)[:, 2].min(),
                                    -1e-3)
        lowest = [gripper_corners_W(g)[:, 2].min()
                  for g in self.block_grasps]
        self.assertLess(min(lowest), -0.01)

    def test_cylinder_grasp_closes_across_the_diameter(self):
        """On an upright 6 cm cylinder the best grasp closes to its
        diameter through its axis, horizontally, from the top."""
        cloud = cylinder_cloud(0.03, 0.1)
        grasps = AntipodalGraspProposer().propose_grasps(
            cloud, table_cloud(), max_grasps=5)
        self.assertTrue(grasps)
        best = grasps[0]
        R_OG = best.X_OG.rotation().matrix()
        self.assertAlmostEqual(best.opening, 0.06, delta=0.002)
        self.assertLess(abs(R_OG[2, 1]), 0.05)
        self.assertLess(np.linalg.norm(best.X_OG.translation()[:2]), 0.003)
        self.assertGreater(R_OG[:, 2] @ DOWN, 0.99)

    def test_single_view_cloud_of_a_turned_cube(self):
        """A cube seen by one camera (no antipodal pair: the far faces are
        missing) is grasped top-down along a face normal, its width taken
        from the visible top face."""
        X_WO = RigidTransform(RollPitchYaw(0.0, 0.0, 0.6), [0.0, 0.0, 0.0])
        points_W = X_WO.multiply(self.block.T).T
        normals_O = np.zeros_like(self.block)
        for axis in range(3):
            centre = BLOCK / 2 if axis == 2 else 0.0
            offset = self.block[:, axis] - centre
            on_face = np.abs(np.abs(offset) - BLOCK / 2) < 1e-9
            normals_O[on_face, axis] = np.sign(offset[on_face])
        normals_W = normals_O @ X_WO.rotation().matrix().T
        p_WCamera = np.array([0.0, -0.45, 0.47])
        seen = np.einsum("ni,ni->n", normals_W, p_WCamera - points_W) > 1e-9
        grasps = AntipodalGraspProposer().propose_grasps(
            points_W[seen], self.table, max_grasps=3)
        self.assertTrue(grasps)
        best = grasps[0]
        self.assertTrue(best.metadata["single_view"])
        self.assertAlmostEqual(best.opening, BLOCK, delta=0.002)
        R_WG = best.X_OG.rotation().matrix()
        self.assertGreater(R_WG[:, 2] @ DOWN, 0.99)
        face_normals = X_WO.rotation().matrix()[:, :2]
        self.assertGreater(np.max(np.abs(face_normals.T @ R_WG[:, 1])),
                           0.99)
        self.assertGreaterEqual(gripper_corners_W(best)[:, 2].min(), -1e-6)

    def test_box_wider_than_the_stroke_has_no_grasp(self):
        """A 0.12 m box (wider than the 85 mm stroke on every side) gives
        an empty list, not an exception."""
        grasps = AntipodalGraspProposer().propose_grasps(
            box_cloud(0.12, spacing=0.004, centre=(0, 0, 0.06)),
            table_cloud())
        self.assertEqual(grasps, [])

    def test_grasps_are_in_the_object_frame(self):
        """With X_FO, the grasps are X_OG: the same grasp on a moved and
        turned block is the same in the block's frame."""
        X_FO = RigidTransform(RollPitchYaw(0.0, 0.0, 0.3), [0.3, -0.1, 0.0])
        cloud_F = X_FO.multiply(self.block.T).T
        grasps = AntipodalGraspProposer().propose_grasps(cloud_F, X_FO=X_FO,
                                                         max_grasps=3)
        p_OG = grasps[0].X_OG.translation()
        self.assertLess(np.linalg.norm(p_OG[:2]), 0.01)
        R_OG = grasps[0].X_OG.rotation().matrix()
        self.assertGreater(np.max(np.abs(R_OG[:, 1])), 0.99)

    def test_preferred_approach_follows_the_cloud_frame(self):
        """A cloud in a camera frame, with X_WF given, still gets a
        top-down grasp in the world."""
        X_WC = RigidTransform(RollPitchYaw(-2.3, 0.0, 0.2), [0.0, -0.4, 0.5])
        cloud_C = X_WC.inverse().multiply(self.block.T).T
        grasps = AntipodalGraspProposer(X_WF=X_WC).propose_grasps(
            cloud_C, max_grasps=3)
        R_WG = (X_WC @ grasps[0].X_OG).rotation().matrix()
        self.assertGreater(R_WG[:, 2] @ DOWN, 0.99)

    def test_deterministic_for_a_seed(self):
        """The same cloud and seed give the same grasps."""
        first = AntipodalGraspProposer().propose_grasps(self.block,
                                                        max_grasps=5)
        for a, b in zip(first, self.block_grasps[:5]):
            np.testing.assert_array_equal(a.X_OG.GetAsMatrix4(),
                                          b.X_OG.GetAsMatrix4())
            self.assertEqual(a.score, b.score)

    def test_small_or_bad_clouds(self):
        """Too few points give no grasps; clouds that are not N x 3 are
        refused, naming the argument."""
        proposer = AntipodalGraspProposer()
        self.assertEqual(proposer.propose_grasps(np.zeros((5, 3))), [])
        with self.assertRaisesRegex(ValueError, "object_points_F"):
            proposer.propose_grasps(np.zeros((100, 2)))
        with self.assertRaisesRegex(ValueError, "scene_points_F"):
            proposer.propose_grasps(self.block, np.zeros((10, 4)))
        with self.assertRaisesRegex(ValueError, "max_grasps"):
            proposer.propose_grasps(self.block, max_grasps=0)

    def test_normals_point_out_of_the_cube(self):
        """PCA normals of a cube's face centres are the face normals,
        pointing outward."""
        cloud = voxel_downsample(box_cloud(BLOCK), 0.003)
        normals = estimate_normals(cloud, 12)
        on_top = np.abs(cloud[:, 2] - cloud[:, 2].max()) < 1e-6
        central = on_top & (np.abs(cloud[:, 0]) < 0.015) & (
            np.abs(cloud[:, 1]) < 0.015)
        np.testing.assert_allclose(normals[central], np.tile(
            [0.0, 0.0, 1.0], (central.sum(), 1)), atol=1e-6)

    def test_a_bar_handle_is_grasped_across_its_own_depth(self):
        """A drawer front seen from the front and above, with a bar handle
        (12 mm square, 10 cm long) 59 mm proud of it: the best grasp
        comes from above across the bar alone, its far finger in the gap
        (the far contact split at the gap), not across bar and front."""
        def grid(u, v):
            a, b = (g.ravel() for g in np.meshgrid(u, v))
            return a, b
        step = 0.002
        # The drawer front (x = 0, facing +x), hidden behind the bar.
        y, z = grid(np.arange(-0.08, 0.08, step), np.arange(0.0, 0.076, step))
        seen = ~((np.abs(y) < 0.05) & (np.abs(z - 0.038) < 0.012))
        front = np.column_stack([np.zeros(seen.sum()), y[seen], z[seen]])
        # The bar's front face (x = 0.071) and top face (z = 0.044).
        y, z = grid(np.arange(-0.05, 0.05, step), np.arange(0.032, 0.044,
                                                           step))
        bar_front = np.column_stack([np.full(y.size, 0.071), y, z])
        y, x = grid(np.arange(-0.05, 0.05, step), np.arange(0.059, 0.071,
                                                           step))
        bar_top = np.column_stack([x, y, np.full(y.size, 0.044)])
        cloud = np.concatenate([front, bar_front, bar_top])
        # The cabinet behind the front, seen from above: the scene.
        x, y = grid(np.arange(-0.2, -0.004, 0.004), np.arange(-0.1, 0.1,
                                                              0.004))
        cabinet = np.column_stack([x, y, np.full(x.size, 0.088)])
        grasps = AntipodalGraspProposer().propose_grasps(cloud, cabinet)
        self.assertTrue(grasps)
        best = grasps[0]
        approach = best.X_OG.rotation().matrix()[:, 2]
        self.assertGreater(float(approach @ DOWN), 0.85)
        self.assertTrue(best.metadata["split_at_gap"])
        self.assertLess(best.opening, 0.02)
        self.assertGreater(best.X_OG.translation()[0], 0.055)
        # A plain block has no gap to split at.
        block = AntipodalGraspProposer().propose_grasps(self.block)
        self.assertFalse(any(g.metadata["split_at_gap"] for g in block))

    def test_bad_config_is_named(self):
        """A minimum width beyond the stroke is refused, naming it."""
        with self.assertRaisesRegex(ValueError, "min_width_m"):
            AntipodalGraspConfig(min_width_m=0.09)
        with self.assertRaisesRegex(ValueError, "max_split_samples"):
            AntipodalGraspConfig(max_split_samples=-1)


if __name__ == "__main__":
    unittest.main()
