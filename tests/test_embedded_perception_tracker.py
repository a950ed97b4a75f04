"""Tests of the embedded point trackers (Lucas-Kanade in 2D, lifted to 3D).

The main test renders a textured block with Drake (VTK) moving slowly on
the table and checks the LK tracks against the block's known motion.
"""

import unittest

import cv2
import numpy as np
from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraConfig, RgbdSensor

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.point_tracker import (
    EmbeddedPointTracker, EmbeddedPointTracker3D, LucasKanadeConfig,
    lift_tracks_to_3d, select_query_points, visible_only_in_masks)
from novaplan_drake.backends.embedded.segmenter import EmbeddedSegmenter
from novaplan_drake.backends.protocols import (
    DepthResult, PointTracker, PointTracker3D, TrackResult)
from novaplan_drake.grounding.depth import (
    lift_pixels_from_depth_image, project_points)
from novaplan_drake.resources import configure_parser
from novaplan_drake.types import (
    CameraIntrinsics, GeneratedVideo, Observation)

NUM_FRAMES = 11  # the query frame and 10 tracked frames


def look_at(p_WC, p_WT) -> RigidTransform:
    """The camera pose X_WC (OpenCV optical frame: z forward, y down) at
    p_WC looking at p_WT, with the image's up towards world +z."""
    z = np.asarray(p_WT, float) - np.asarray(p_WC, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p_WC)


def block_pose(frame: int) -> RigidTransform:
    """The block's slow motion on the table: 2.4 mm and 1.15 deg of yaw
    per frame."""
    return RigidTransform(RollPitchYaw(0.0, 0.0, 0.4 + 0.02 * frame),
                          [0.002 * frame, 0.0013 * frame, 0.0254])


class RenderedBlock:
    """A red block (5.08 cm, textured) on the table, rendered with VTK by
    an RgbdSensor 0.65 m away, moved frame by frame by its free-body
    pose."""

    def __init__(self):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        parser = configure_parser(Parser(plant))
        table = parser.AddModelsFromUrl(
            "package://novaplan_models/scene/table.sdf")[0]
        parser.AddModelsFromUrl(
            "package://novaplan_models/scene/block_red.sdf")
        plant.WeldFrames(plant.world_frame(),
                         plant.GetFrameByName("table_top", table))
        plant.Finalize()
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(
            RenderEngineVtkParams()))
        # A 30 deg vertical field of view makes the block ~60 px wide, so
        # its speckle texture is resolved rather than aliased.
        config = CameraConfig(width=640, height=360, renderer_name="vtk",
                              focal=CameraConfig.FovDegrees(y=30.0))
        color_camera, depth_camera = config.MakeCameras()
        info = color_camera.core().intrinsics()
        self.intrinsics = CameraIntrinsics(
            info.width(), info.height(), info.focal_x(), info.focal_y(),
            info.center_x(), info.center_y())
        self.X_WC = look_at([0.0, -0.45, 0.47], [0.0, 0.0, 0.025])
        sensor = builder.AddSystem(RgbdSensor(
            parent_id=scene_graph.world_frame_id(), X_PB=self.X_WC,
            color_camera=color_camera, depth_camera=depth_camera))
        builder.Connect(scene_graph.get_query_output_port(),
                        sensor.query_object_input_port())
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        plant_context = plant.GetMyMutableContextFromRoot(context)
        sensor_context = sensor.GetMyContextFromRoot(context)
        block = plant.GetBodyByName("block_red")
        self.block_label = int(block.index())
        frames, depths, labels, self.X_WB = [], [], [], []
        for frame in range(NUM_FRAMES):
            X_WB = block_pose(frame)
            plant.SetFreeBodyPose(plant_context, block, X_WB)
            frames.append(np.array(sensor.color_image_output_port().Eval(
                sensor_context).data[:, :, :3]))
            depths.append(np.array(sensor.depth_image_32F_output_port().Eval(
                sensor_context).data[:, :, 0]))
            labels.append(np.array(sensor.label_image_output_port().Eval(
                sensor_context).data[:, :, 0], dtype=np.int32))
            self.X_WB.append(X_WB)
        self.frames = np.stack(frames)
        depth = np.stack(depths).astype(np.float32)
        depth[~np.isfinite(depth)] = np.nan
        self.depth = depth
        self.labels = np.stack(labels)
        self.block_mask = self.labels == self.block_label

    def video(self) -> GeneratedVideo:
        """The rendering as a twin video with its hidden channels."""
        return GeneratedVideo(
            frames=self.frames, fps=16.0, prompt="slide the red block",
            seed=11, backend="embedded_twin",
            hidden={hidden.DEPTH: self.depth, hidden.LABELS: self.labels,
                    hidden.LABEL_NAMES: {self.block_label: "block_red",
                                         1: "table"},
                    hidden.INTRINSICS: self.intrinsics})

    def observation(self) -> Observation:
        """The real frame the video was conditioned on (frame 0)."""
        return Observation(rgb=self.frames[0], depth=self.depth[0],
                           intrinsics=self.intrinsics, X_WC=self.X_WC)

    def block_points(self, pixels) -> np.ndarray:
        """Frame-0 pixels on the block, back-projected with the rendered
        depth into the block frame: p_BQ (N x 3)."""
        p_CQ = lift_pixels_from_depth_image(pixels, self.depth[0],
                                            self.intrinsics)
        X_BC = self.X_WB[0].inverse() @ self.X_WC
        return X_BC.multiply(p_CQ.T).T

    def points_in_camera(self, p_BQ, frame) -> np.ndarray:
        X_CB = self.X_WC.inverse() @ self.X_WB[frame]
        return X_CB.multiply(p_BQ.T).T

    def true_pixels(self, p_BQ, frame) -> np.ndarray:
        """Where the block's points project in a frame: the truth."""
        return project_points(self.points_in_camera(p_BQ, frame),
                              self.intrinsics)


class RenderedBlockTrackingTest(unittest.TestCase):

    @classmethod
    def setUpClass(cls):
        cls.scene = RenderedBlock()
        cls.queries = select_query_points(
            cls.scene.frames[0], cls.scene.block_mask[0], num_points=100,
            min_distance=4, erosion=3)
        cls.tracks = EmbeddedPointTracker().track_points(
            cls.scene.frames, cls.queries, 0)

    def test_tracker_satisfies_the_protocols(self):
        """The 2D and 3D trackers are a PointTracker and a
        PointTracker3D (runtime_checkable)."""
        self.assertIsInstance(EmbeddedPointTracker(), PointTracker)
        self.assertIsInstance(EmbeddedPointTracker3D(), PointTracker3D)

    def test_query_points_are_corners_on_the_block(self):
        """The textured block yields many corners, all inside its mask
        eroded by 3 px."""
        self.assertGreater(self.queries.shape[0], 40)
        distance = cv2.distanceTransform(
            self.scene.block_mask[0].astype(np.uint8), cv2.DIST_L2, 5)
        rows = np.round(self.queries[:, 1]).astype(int)
        columns = np.round(self.queries[:, 0]).astype(int)
        self.assertTrue(np.all(distance[rows, columns] >= 3.0))

    def test_lk_median_error_is_under_a_pixel_over_ten_frames(self):
        """On the rendered textured block the LK tracks' median error
        against the projected true motion stays under 1 px in each of the
        10 frames, with most points still visible."""
        p_BQ = self.scene.block_points(self.queries)
        medians = []
        for frame in range(1, NUM_FRAMES):
            visible = self.tracks.visibility[frame]
            self.assertGreater(visible.mean(), 0.8)
            truth = self.scene.true_pixels(p_BQ, frame)
            errors = np.linalg.norm(
                self.tracks.tracks_px[frame][visible] - truth[visible],
                axis=1)
            medians.append(float(np.median(errors)))
        self.assertLess(max(medians), 1.0, medians)

    def test_query_frame_holds_the_queries(self):
        """Frame 0 of the tracks is the query points, all visible."""
        np.testing.assert_allclose(self.tracks.tracks_px[0], self.queries,
                                   atol=1e-4)
        self.assertTrue(self.tracks.visibility[0].all())
        self.assertEqual(self.tracks.tracks_px.dtype, np.float32)

    def test_backward_tracking_from_a_later_query_frame(self):
        """Points queried in the last frame are tracked back to frame 0
        under a pixel of the truth."""
        last = NUM_FRAMES - 1
        queries = select_query_points(self.scene.frames[last],
                                      self.scene.block_mask[last], 60, 4, 3)
        tracks = EmbeddedPointTracker().track_points(self.scene.frames,
                                                     queries, last)
        p_CQ = lift_pixels_from_depth_image(queries, self.scene.depth[last],
                                            self.scene.intrinsics)
        X_BC = self.scene.X_WB[last].inverse() @ self.scene.X_WC
        truth = self.scene.true_pixels(X_BC.multiply(p_CQ.T).T, 0)
        visible = tracks.visibility[0]
        errors = np.linalg.norm(tracks.tracks_px[0][visible]
                                - truth[visible], axis=1)
        self.assertLess(np.median(errors), 1.0)

    def test_colour_segmentation_matches_the_rendered_label(self):
        """On the rendered frame the palette-colour mask of 'red block'
        matches the label mask (IoU > 0.9): the HSV ranges hold under
        Drake's lighting."""
        masks = EmbeddedSegmenter().segment(self.scene.frames[:1],
                                            "red block").masks
        truth = self.scene.block_mask[:1]
        self.assertGreater(np.sum(masks & truth) / np.sum(masks | truth),
                           0.9)

    def test_3d_tracks_follow_the_block_in_metres(self):
        """The 3D tracker segments the block by label, calibrates the
        relative depth on frame 0 against the sensor depth and lifts the
        tracks: median 3D error under 1 cm in every frame."""
        result = EmbeddedPointTracker3D().track_points_3d(
            self.scene.video(), object_prompt="the red block",
            conditioning_observation=self.scene.observation())
        self.assertGreater(result.points_C.shape[1], 40)
        self.assertIsNotNone(result.metadata["depth_calibration"])
        p_CQ0 = result.points_C[0].astype(np.float64)
        good = np.all(np.isfinite(p_CQ0), axis=1)
        # The truth: frame 0's rendered depth at the query pixels, moved
        # with the block.
        queries = np.asarray(result.metadata["query_points_px"])
        p_BQ = self.scene.block_points(queries)
        for frame in range(NUM_FRAMES):
            visible = result.visibility[frame] & good
            self.assertGreater(visible.mean(), 0.7)
            truth = self.scene.points_in_camera(p_BQ, frame)
            errors = np.linalg.norm(result.points_C[frame][visible]
                                    - truth[visible], axis=1)
            self.assertLess(np.median(errors), 0.01, frame)
        flow = result.to_object_flow()
        self.assertEqual(flow.points_C.shape, result.points_C.shape)

    def test_3d_points_off_the_object_mask_are_hidden(self):
        """Where the labels say the block is covered (its right half from
        frame 5 on, as a hand would cover it), its points are not
        visible, while the left half's are."""
        video = self.scene.video()
        labels = video.hidden[hidden.LABELS].copy()
        middles = [int(np.median(np.nonzero(mask)[1]))
                   for mask in self.scene.block_mask]
        for frame in range(5, NUM_FRAMES):
            covered = labels[frame, :, middles[frame]:]
            covered[covered == self.scene.block_label] = 1
        channels = dict(video.hidden, **{hidden.LABELS: labels})
        occluded = GeneratedVideo(frames=video.frames, fps=16.0, prompt="",
                                  seed=11, backend="embedded_twin",
                                  hidden=channels)
        result = EmbeddedPointTracker3D().track_points_3d(
            occluded, object_prompt="red block",
            conditioning_observation=self.scene.observation())
        tracks_u = np.asarray(result.metadata["tracks_2d"].tracks_px)[..., 0]
        for frame in range(5, NUM_FRAMES):
            right = tracks_u[frame] > middles[frame] + 4
            left = tracks_u[frame] < middles[frame] - 4
            self.assertFalse(np.any(result.visibility[frame][right]))
            self.assertGreater(result.visibility[frame][left].mean(), 0.8)

    def test_3d_tracker_uses_given_metric_depth(self):
        """Metric depth given by the caller is used as is (no
        calibration), and explicit query pixels are honoured."""
        depth = DepthResult(depth=self.scene.depth, is_metric=True,
                            intrinsics=self.scene.intrinsics)
        result = EmbeddedPointTracker3D().track_points_3d(
            self.scene.frames, object_prompt="red block",
            conditioning_observation=self.scene.observation(), depth=depth,
            query_points_px=self.queries[:20])
        self.assertIsNone(result.metadata["depth_calibration"])
        self.assertEqual(result.points_C.shape, (NUM_FRAMES, 20, 3))
        truth = self.scene.points_in_camera(
            self.scene.block_points(self.queries[:20]), 0)
        np.testing.assert_allclose(result.points_C[0], truth, atol=1e-4)

    def test_3d_tracker_without_depth_needs_the_hidden_depth(self):
        """Bare frames and no depth: MissingHiddenChannelError naming
        'depth' (the embedded depth needs the twin's video)."""
        with self.assertRaisesRegex(hidden.MissingHiddenChannelError,
                                    "'depth'"):
            EmbeddedPointTracker3D().track_points_3d(
                self.scene.frames, object_prompt="red block",
                conditioning_observation=self.scene.observation())

    def test_3d_tracker_empty_mask_gives_an_empty_result(self):
        """An object with no pixels gives a result with no points and a
        reason, not an error."""
        result = EmbeddedPointTracker3D().track_points_3d(
            self.scene.frames, object_prompt="purple block",
            conditioning_observation=self.scene.observation())
        self.assertEqual(result.points_C.shape, (NUM_FRAMES, 0, 3))
        self.assertIn("no query points", result.metadata["reason"])

    def test_3d_tracker_needs_the_conditioning_observation(self):
        """A missing conditioning observation is named."""
        with self.assertRaisesRegex(ValueError, "conditioning_observation"):
            EmbeddedPointTracker3D().track_points_3d(
                self.scene.video(), object_prompt="red block",
                conditioning_observation=None)


def textured_frames(shifts, size=(120, 160), seed=0):
    """Frames of one smooth random texture translated by (du, dv) each."""
    generator = np.random.default_rng(seed)
    base = generator.random((size[0] * 2, size[1] * 2)).astype(np.float32)
    base = cv2.GaussianBlur(base, (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    frames = []
    for du, dv in shifts:
        moved = cv2.warpAffine(
            base, np.float32([[1, 0, du - size[1] / 2],
                              [0, 1, dv - size[0] / 2]]),
            (size[1], size[0]), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT)
        gray = np.clip(moved, 0, 255).astype(np.uint8)
        frames.append(np.repeat(gray[:, :, None], 3, axis=2))
    return np.stack(frames)


GRID = np.array([[u, v] for u in range(40, 121, 10)
                 for v in range(30, 91, 10)], dtype=float)


class SyntheticTrackingTest(unittest.TestCase):

    def test_translation_is_tracked_exactly(self):
        """A texture translated by 1.5 px per frame is tracked to 0.1 px."""
        shifts = [(1.5 * t, 0.5 * t) for t in range(6)]
        tracks = EmbeddedPointTracker().track_points(
            textured_frames(shifts), GRID)
        for t, (du, dv) in enumerate(shifts):
            np.testing.assert_allclose(tracks.tracks_px[t], GRID + [du, dv],
                                       atol=0.1)
        self.assertTrue(tracks.visibility.all())

    def test_points_leaving_the_image_become_invisible(self):
        """Points carried past the right edge are invisible and NaN; the
        points well inside stay visible."""
        shifts = [(10.0 * t, 0.0) for t in range(7)]
        tracks = EmbeddedPointTracker().track_points(
            textured_frames(shifts), GRID)
        for t, (du, _) in enumerate(shifts):
            u = GRID[:, 0] + du
            visible = tracks.visibility[t]
            self.assertFalse(np.any(visible & (u > 159.0)), t)
            self.assertTrue(np.all(visible[u <= 159.0 - 10.0]), t)
            self.assertTrue(np.all(np.isnan(tracks.tracks_px[t][u > 159.0])))
        self.assertGreater(np.count_nonzero(~tracks.visibility[-1]), 20)

    def test_forward_backward_check_loses_points_for_good(self):
        """A frame of different content fails the forward-backward check;
        the lost points stay lost (NaN, invisible) in later frames even
        when the texture returns."""
        shifts = [(1.0 * t, 0.0) for t in range(6)]
        frames = textured_frames(shifts)
        frames[3] = textured_frames([(0.0, 0.0)], seed=99)[0]
        tracks = EmbeddedPointTracker().track_points(frames, GRID)
        self.assertTrue(tracks.visibility[2].all())
        lost = ~tracks.visibility[3]
        self.assertGreater(lost.mean(), 0.8)
        self.assertFalse(np.any(tracks.visibility[4:][:, lost]))
        self.assertTrue(np.all(np.isnan(tracks.tracks_px[5][lost])))

    def test_occluded_points_are_reacquired_as_themselves(self):
        """With reacquire_lost_points, points hidden by an occluder for two
        frames are predicted from their neighbours (invisible), then seen
        again at their true positions (within 0.5 px) once it has gone."""
        shifts = [(1.0 * t, 0.5 * t) for t in range(8)]
        frames = textured_frames(shifts)
        occluder = (slice(40, 80), slice(60, 100))
        frames[3][occluder] = 128
        frames[4][occluder] = 128
        config = LucasKanadeConfig(reacquire_lost_points=True)
        tracks = EmbeddedPointTracker(config).track_points(frames, GRID)
        # Points at least half an LK window inside the occluder in frame 3
        # (they moved by (3, 1.5) px); those nearer its edge may still
        # lock onto the texture beside it.
        u, v = GRID[:, 0] + 3.0, GRID[:, 1] + 1.5
        covered = (u >= 70) & (u < 90) & (v >= 50) & (v < 70)
        self.assertGreater(np.count_nonzero(covered), 3)
        self.assertFalse(np.any(tracks.visibility[3][covered]))
        self.assertTrue(np.all(np.isfinite(tracks.tracks_px[3][covered])))
        self.assertTrue(np.all(tracks.visibility[7]))
        truth = GRID + list(shifts[7])
        np.testing.assert_allclose(tracks.tracks_px[7][covered],
                                   truth[covered], atol=0.5)
        errors = np.linalg.norm(tracks.tracks_px[7] - truth, axis=1)
        self.assertLess(np.median(errors), 0.1)
        plain = EmbeddedPointTracker().track_points(frames, GRID)
        self.assertFalse(np.any(plain.visibility[7][covered]))

    def test_per_point_query_frames(self):
        """Points may be queried in different frames; each is at its
        query pixel in its query frame."""
        shifts = [(1.0 * t, 0.0) for t in range(5)]
        frames = textured_frames(shifts)
        queries = GRID[:4]
        query_frames = np.array([0, 1, 2, 4])
        tracks = EmbeddedPointTracker().track_points(frames, queries,
                                                     query_frames)
        for n, frame in enumerate(query_frames):
            np.testing.assert_allclose(tracks.tracks_px[frame, n],
                                       queries[n], atol=1e-4)
            np.testing.assert_allclose(
                tracks.tracks_px[0, n], queries[n] - [frame, 0], atol=0.1)

    def test_motion_prediction_keeps_a_small_fast_object(self):
        """A 40 px patch accelerating to 29 px per frame over a static
        texture is lost without the constant-velocity prediction, and
        kept to under a pixel with it."""
        background = textured_frames([(0, 0)], size=(120, 320), seed=1)[0]
        patch = textured_frames([(0, 0)], size=(40, 40), seed=2)[0]
        s = np.linspace(0.0, 1.0, 16)
        left = np.round(10 + 230 * (10 * s ** 3 - 15 * s ** 4
                                    + 6 * s ** 5)).astype(int)
        frames = np.stack([background] * 16)
        for t, u in enumerate(left):
            frames[t, 40:80, u:u + 40] = patch[:40, :40]
        queries = np.array([[10 + a, 40 + b] for a in range(8, 33, 6)
                            for b in range(8, 33, 6)], float)
        plain = EmbeddedPointTracker(LucasKanadeConfig(
            predict_motion=False)).track_points(frames, queries)
        self.assertFalse(plain.visibility[8].any())
        predicted = EmbeddedPointTracker().track_points(frames, queries)
        visible = predicted.visibility[-1]
        self.assertGreaterEqual(np.count_nonzero(visible), 6)
        truth = queries + [left[-1] - 10, 0]
        errors = np.linalg.norm(predicted.tracks_px[-1][visible]
                                - truth[visible], axis=1)
        self.assertLess(errors.max(), 1.0)

    def test_points_off_the_mask_are_not_visible(self):
        """visible_only_in_masks hides tracked points that fall off the
        object's (dilated) mask and keeps their positions."""
        pixels = np.array([[10.0, 10.0], [30.0, 10.0]])
        tracks = TrackResult(
            tracks_px=np.repeat(pixels[None], 2, axis=0).astype(np.float32),
            visibility=np.ones((2, 2), bool), query_points_px=pixels,
            query_frame_indices=np.zeros(2, np.int64))
        masks = np.zeros((2, 20, 40), bool)
        masks[:, 5:15, 5:15] = True
        masks[1, 5:15, 27:29] = True  # 2 px short of the second point
        result = visible_only_in_masks(tracks, masks, tolerance_px=2)
        np.testing.assert_array_equal(result.visibility,
                                      [[True, False], [True, True]])
        np.testing.assert_array_equal(result.tracks_px, tracks.tracks_px)

    def test_bad_queries_are_named(self):
        """Malformed queries and query frames are refused, naming them."""
        frames = textured_frames([(0, 0), (1, 0)])
        tracker = EmbeddedPointTracker()
        with self.assertRaisesRegex(ValueError, "query_points_px"):
            tracker.track_points(frames, np.zeros((3, 3)))
        with self.assertRaisesRegex(ValueError, "query_frame_indices"):
            tracker.track_points(frames, GRID, 5)
        with self.assertRaisesRegex(ValueError, "query_frame_indices"):
            tracker.track_points(frames, GRID, np.zeros(2, int))
        with self.assertRaisesRegex(ValueError, "frames"):
            tracker.track_points(frames[..., 0], GRID)

    def test_select_query_points_empty_mask_gives_no_points(self):
        """An empty (or fully eroded) mask gives a 0 x 2 array; a mask of
        another size is refused."""
        frame = textured_frames([(0, 0)])[0]
        mask = np.zeros(frame.shape[:2], bool)
        self.assertEqual(select_query_points(frame, mask, 10).shape, (0, 2))
        mask[50:53, 50:53] = True
        self.assertEqual(select_query_points(frame, mask, 10,
                                             erosion=2).shape, (0, 2))
        with self.assertRaisesRegex(ValueError, "mask shape"):
            select_query_points(frame, mask[:10], 10)

    def test_lift_tracks_rescales_to_the_depth_grid(self):
        """Tracks on a 160 x 120 video lift through an 80 x 60 depth grid
        of a plane at 1 m to points with z = 1 and the right x, y."""
        pixels = np.array([[79.5, 59.5], [129.5, 59.5]])
        tracks = TrackResult(
            tracks_px=np.repeat(pixels[None], 2, axis=0).astype(np.float32),
            visibility=np.ones((2, 2), bool), query_points_px=pixels,
            query_frame_indices=np.zeros(2, np.int64))
        # The half-resolution grid: pixel centres map as (u + 0.5) / 2 - 0.5.
        depth_intrinsics = CameraIntrinsics(80, 60, 50.0, 50.0, 39.5, 29.5)
        result = lift_tracks_to_3d(tracks, np.ones((2, 60, 80), np.float32),
                                   depth_intrinsics, (160, 120))
        np.testing.assert_allclose(result.points_C[0],
                                   [[0, 0, 1], [0.5, 0, 1]], atol=1e-6)


if __name__ == "__main__":
    unittest.main()
