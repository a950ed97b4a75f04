"""Tests of the episode visualizer through Drake's harness."""

import unittest

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform

from novaplan_drake.planner import Phase, PlannerState
from novaplan_drake.types import (
    Action,
    CameraIntrinsics,
    GeneratedVideo,
    GroundedMotion,
    MotionSourceKind,
    Observation,
    ReferenceVideo,
)
from novaplan_drake.visualization import EpisodeVisualizer


class TestEpisodeVisualizer(unittest.TestCase):
    def test_draws_phase_reference_and_path(self):
        """A forced publish draws the three overlays in Meshcat."""
        meshcat = Meshcat()
        dut = EpisodeVisualizer(meshcat)
        context = dut.CreateDefaultContext()
        dut.GetInputPort("planner_state").FixValue(
            context, PlannerState(phase=Phase.EXECUTE))
        frames = np.zeros((3, 18, 32, 3), np.uint8)
        observation = Observation(
            rgb=frames[0], depth=np.ones((18, 32), np.float32),
            intrinsics=CameraIntrinsics(32, 18, 20, 20, 16, 9),
            X_WC=RigidTransform())
        reference = ReferenceVideo(
            id=1, video=GeneratedVideo(frames=frames, fps=16, prompt="",
                                       seed=0, backend="fake"),
            action=Action("put the red block on the blue block",
                          "block_red"), observation=observation)
        dut.GetInputPort("reference_video").FixValue(context, reference)
        motion = GroundedMotion(
            id=1, source=MotionSourceKind.OBJECT, valid=True,
            times=np.array([0.0, 1.0]),
            X_WE=(RigidTransform([0.4, 0, 0.2]), RigidTransform([0.5, 0,
                                                                 0.3])))
        dut.GetInputPort("grounded_motion").FixValue(context, motion)
        dut.ForcedPublish(context)
        for path in ("/novaplan/phase", "/novaplan/reference_final_frame",
                     "/novaplan/ee_path"):
            self.assertTrue(meshcat.HasPath(path), path)


if __name__ == "__main__":
    unittest.main()
