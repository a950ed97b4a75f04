"""The embedded perception backends, in one place.

CPU-only, weight-free and deterministic with a seed (shared/DESIGN.md
section 5); each implements one role protocol of backends/protocols.py:

  DepthEstimator     EmbeddedDepthEstimator   (depth_estimator.py)
  Segmenter          EmbeddedSegmenter        (segmenter.py)
  PointTracker       EmbeddedPointTracker     (point_tracker.py)
  PointTracker3D     EmbeddedPointTracker3D   (point_tracker.py)
  HandPoseEstimator  EmbeddedHandPoseEstimator (hand_pose.py)
  GraspProposer      AntipodalGraspProposer   (grasp_proposer.py)

The depth, hand and (label) segmentation backends read the hidden channels
of the twin's GeneratedVideo (hidden.py), so the grounding passes the
video itself as `frames` (see _video_input.py); the point tracker, the
colour segmentation and the grasp proposer need only pixels or points and
work on real data too.
"""

from novaplan_drake.backends.embedded.depth_estimator import (
    EmbeddedDepthConfig,
    EmbeddedDepthEstimator,
)
from novaplan_drake.backends.embedded.grasp_proposer import (
    AntipodalGraspConfig,
    AntipodalGraspProposer,
    estimate_normals,
)
from novaplan_drake.backends.embedded.hand_pose import (
    EmbeddedHandPoseConfig,
    EmbeddedHandPoseEstimator,
)
from novaplan_drake.backends.embedded.point_tracker import (
    EmbeddedPointTracker,
    EmbeddedPointTracker3D,
    EmbeddedPointTracker3DConfig,
    LucasKanadeConfig,
    lift_tracks_to_3d,
    select_query_points,
    visible_only_in_masks,
)
from novaplan_drake.backends.embedded.segmenter import (
    PALETTE_HSV_RANGES,
    EmbeddedSegmenter,
    EmbeddedSegmenterConfig,
)

__all__ = [
    "AntipodalGraspConfig",
    "AntipodalGraspProposer",
    "EmbeddedDepthConfig",
    "EmbeddedDepthEstimator",
    "EmbeddedHandPoseConfig",
    "EmbeddedHandPoseEstimator",
    "EmbeddedPointTracker",
    "EmbeddedPointTracker3D",
    "EmbeddedPointTracker3DConfig",
    "EmbeddedSegmenter",
    "EmbeddedSegmenterConfig",
    "LucasKanadeConfig",
    "PALETTE_HSV_RANGES",
    "estimate_normals",
    "lift_tracks_to_3d",
    "select_query_points",
    "visible_only_in_masks",
]
