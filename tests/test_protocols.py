"""Tests of the backend protocols, their result types and error family."""

import inspect

import numpy as np
import pytest
from pydrake.math import RigidTransform

from novaplan_drake.backends.protocols import (
    BackendError,
    BackendJobFailedError,
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
    DepthEstimator,
    DepthResult,
    GraspCandidate,
    GraspProposer,
    HandPoseEstimator,
    PointTracker,
    PointTracker3D,
    SegmentationResult,
    Segmenter,
    Track3DResult,
    TrackResult,
    VideoGenerator,
)
from novaplan_drake.backends.remote import (
    HandFlowServiceConfig,
    ObjectFlowServiceConfig,
    RemoteHandPoseEstimator,
    RemoteObjectFlowClient,
    RemoteVideoGenerator,
    VideoServiceConfig,
)
from novaplan_drake.types import CameraIntrinsics

# Nothing listens here; constructing a client makes no request.
UNUSED_URL = "http://127.0.0.1:9"


@pytest.fixture(scope="module")
def remote_clients():
    clients = {
        "video": RemoteVideoGenerator(VideoServiceConfig(base_url=UNUSED_URL)),
        "object_flow": RemoteObjectFlowClient(
            ObjectFlowServiceConfig(base_url=UNUSED_URL)),
        "hand_flow": RemoteHandPoseEstimator(
            HandFlowServiceConfig(base_url=UNUSED_URL)),
    }
    yield clients
    for client in clients.values():
        client.close()


# Which protocols each remote client claims (backends/remote/__init__.py).
CLAIMS = {
    "video": [VideoGenerator],
    "object_flow": [DepthEstimator, Segmenter, PointTracker3D],
    "hand_flow": [HandPoseEstimator],
}
ALL_PROTOCOLS = [VideoGenerator, DepthEstimator, Segmenter, PointTracker,
                 PointTracker3D, HandPoseEstimator, GraspProposer]


def protocol_methods(protocol):
    return [name for name, value in vars(protocol).items()
            if callable(value) and not name.startswith("_")]


@pytest.mark.parametrize("name", sorted(CLAIMS))
def test_remote_clients_satisfy_their_protocols(remote_clients, name):
    """Each remote client is an instance of exactly the protocols it
    claims (runtime_checkable isinstance)."""
    client = remote_clients[name]
    for protocol in ALL_PROTOCOLS:
        assert isinstance(client, protocol) == (protocol in CLAIMS[name]), \
            (name, protocol.__name__)


@pytest.mark.parametrize("name", sorted(CLAIMS))
def test_remote_signatures_match_the_protocols(remote_clients, name):
    """The remote methods take the protocol's parameters, by the same names
    and kinds (isinstance only checks that the methods exist)."""
    client = remote_clients[name]
    for protocol in CLAIMS[name]:
        for method in protocol_methods(protocol):
            expected = inspect.signature(getattr(protocol, method))
            actual = inspect.signature(getattr(type(client), method))
            assert [(p.name, p.kind) for p in actual.parameters.values()] \
                == [(p.name, p.kind) for p in expected.parameters.values()], \
                (name, method)


def test_a_minimal_backend_satisfies_a_protocol():
    """Any class with the protocol's methods qualifies; no inheritance."""

    class FixedGrasps:
        def propose_grasps(self, object_points_F, scene_points_F=None, *,
                           X_FO=None, max_grasps=10):
            return [GraspCandidate(X_OG=RigidTransform(), score=1.0)]

    assert isinstance(FixedGrasps(), GraspProposer)
    assert not isinstance(FixedGrasps(), PointTracker)


def test_depth_result_validates_shape_and_grid():
    """DepthResult needs T x h x w float32 and intrinsics of its grid."""
    depth = np.zeros((2, 6, 8), np.float32)
    result = DepthResult(depth=depth, is_metric=True,
                         intrinsics=CameraIntrinsics(8, 6, 5, 5, 4, 3))
    assert result.num_frames == 2
    with pytest.raises(ValueError, match="DepthResult.depth"):
        DepthResult(depth=depth.astype(np.float64), is_metric=True)
    with pytest.raises(ValueError, match="DepthResult.depth"):
        DepthResult(depth=depth[0], is_metric=False)
    with pytest.raises(ValueError, match="DepthResult.intrinsics"):
        DepthResult(depth=depth, is_metric=True,
                    intrinsics=CameraIntrinsics(16, 12, 5, 5, 4, 3))


def test_segmentation_result_validates_masks():
    """SegmentationResult needs T x H x W bool masks."""
    masks = np.zeros((3, 4, 5), bool)
    assert SegmentationResult(masks=masks, prompt="cup").num_frames == 3
    with pytest.raises(ValueError, match="SegmentationResult.masks"):
        SegmentationResult(masks=masks.astype(np.float32), prompt="cup")


def test_track_result_validates_shapes():
    """TrackResult checks tracks, visibility, queries and query frames
    against each other."""
    good = dict(tracks_px=np.zeros((4, 3, 2), np.float32),
                visibility=np.ones((4, 3), bool),
                query_points_px=np.zeros((3, 2)),
                query_frame_indices=np.zeros(3, np.int64))
    TrackResult(**good)
    for field, bad, message in [
            ("tracks_px", np.zeros((4, 3, 3)), "tracks_px"),
            ("visibility", np.ones((4, 3), np.float32), "visibility"),
            ("query_points_px", np.zeros((2, 2)), "query_points_px"),
            ("query_frame_indices", np.zeros(3), "query_frame_indices")]:
        with pytest.raises(ValueError, match=message):
            TrackResult(**{**good, field: bad})


def test_track_3d_result_validates_and_converts():
    """Track3DResult checks its shapes and becomes an ObjectFlow with 0/1
    visibility."""
    points = np.zeros((4, 3, 3), np.float32)
    visibility = np.ones((4, 3), bool)
    visibility[1, 2] = False
    result = Track3DResult(points_C=points, visibility=visibility,
                           query_frame_indices=np.zeros(3, np.int64))
    flow = result.to_object_flow()
    assert flow.points_C.shape == (4, 3, 3)
    assert flow.visibility[1, 2] == 0.0 and flow.visibility[0, 0] == 1.0
    with pytest.raises(ValueError, match="points_C"):
        Track3DResult(points_C=points[..., :2], visibility=visibility,
                      query_frame_indices=np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="visibility"):
        Track3DResult(points_C=points, visibility=visibility[:, :2],
                      query_frame_indices=np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="query_frame_indices"):
        Track3DResult(points_C=points, visibility=visibility,
                      query_frame_indices=np.zeros(2, np.int64))


def test_grasp_candidate_validates():
    """GraspCandidate needs a RigidTransform, a finite score and a
    non-negative opening."""
    GraspCandidate(X_OG=RigidTransform(), score=0.5, opening=0.04)
    with pytest.raises(ValueError, match="X_OG"):
        GraspCandidate(X_OG=np.eye(4), score=0.5)
    with pytest.raises(ValueError, match="score"):
        GraspCandidate(X_OG=RigidTransform(), score=float("nan"))
    with pytest.raises(ValueError, match="opening"):
        GraspCandidate(X_OG=RigidTransform(), score=0.5, opening=-0.01)


def test_backend_errors_name_service_endpoint_and_reason():
    """Every backend error is a RuntimeError whose message names the
    service, the endpoint, the reason, the status and the job."""
    error = BackendJobFailedError("object-flow service",
                                  "GET /status/<job_id>", "job failed: OOM",
                                  status=200, job_id="abc")
    assert str(error) == ("object-flow service GET /status/<job_id>: job "
                          "failed: OOM (HTTP 200, job abc)")
    assert isinstance(error, BackendResponseError)
    for error_class in (BackendTimeoutError, BackendUnavailableError,
                        BackendResponseError, BackendJobFailedError):
        assert issubclass(error_class, BackendError)
        assert issubclass(error_class, RuntimeError)
    plain = BackendTimeoutError("video service", "POST /submit", "slow")
    assert str(plain) == "video service POST /submit: slow"
    assert plain.status is None and plain.job_id is None
