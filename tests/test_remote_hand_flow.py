"""Tests of the hand-flow service client against a loopback fake
(novaplan-interop.md section 5)."""

import base64
import io
import json

import numpy as np
import pytest

import fakes_novaplan_services as fakes
from novaplan_drake.backends.protocols import (
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
)
from novaplan_drake.backends.remote.hand_flow_service import (
    HAMER_KEYPOINT_NAMES,
    HAMER_TO_PROJECT_ORDER,
    HandFlowServiceConfig,
    RemoteHandPoseEstimator,
)
from novaplan_drake.backends.remote.http import HttpConfig
from novaplan_drake.types import (
    HAND_KEYPOINT_NAMES,
    CameraIntrinsics,
    fingertip_index,
)

NUM_FRAMES, WIDTH, HEIGHT = 4, 64, 48
FRAMES = fakes.synthetic_frames(NUM_FRAMES, WIDTH, HEIGHT, seed=3)
INTRINSICS = CameraIntrinsics(WIDTH, HEIGHT, 60.0, 62.0, 32.0, 24.0)


def fast_config(url, **overrides) -> HandFlowServiceConfig:
    settings = dict(base_url=url, http=HttpConfig(
        connect_timeout_s=1.0, request_timeout_s=2.0, max_attempts=3,
        retry_backoff_s=0.001))
    settings.update(overrides)
    return HandFlowServiceConfig(**settings)


def project(points, K):
    return np.stack([K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2],
                     K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]], 1)


@pytest.fixture
def service():
    with fakes.FakeHandFlowService() as fake:
        yield fake


@pytest.fixture
def estimator(service):
    estimator = RemoteHandPoseEstimator(fast_config(service.url))
    yield estimator
    estimator.close()


def test_hand_track_happy_path(estimator):
    """Every frame's 21 keypoints come back in camera frame and in pixels
    (projected with the service's K_REAL), all frames valid."""
    track = estimator.estimate_hand_track(FRAMES, intrinsics=INTRINSICS)
    assert track.keypoints_C.shape == (NUM_FRAMES, 21, 3)
    assert track.keypoints_px.shape == (NUM_FRAMES, 21, 2)
    assert track.valid.all()
    for t in range(NUM_FRAMES):
        expected = fakes.fake_hand_keypoints(t)
        np.testing.assert_allclose(track.keypoints_C[t], expected)
        np.testing.assert_allclose(track.keypoints_px[t],
                                   project(expected, INTRINSICS.matrix()))
    assert track.hand_mask is None


def test_keypoint_order_maps_pinky_to_little():
    """HaMeR's order (wrist, thumb..pinky x mcp/pip/dip/tip) maps by name
    onto types.HAND_KEYPOINT_NAMES, pinky being the little finger."""
    translated = [HAMER_KEYPOINT_NAMES[i].replace("pinky", "little")
                  for i in HAMER_TO_PROJECT_ORDER]
    assert tuple(translated) == HAND_KEYPOINT_NAMES
    assert HAMER_KEYPOINT_NAMES[HAMER_TO_PROJECT_ORDER[
        fingertip_index("little")]] == "pinky_tip"
    # The documented layout: wrist 0, thumb 1-4, ..., pinky 17-20.
    assert HAMER_KEYPOINT_NAMES.index("index_mcp") == 5
    assert HAMER_KEYPOINT_NAMES.index("pinky_tip") == 20


def test_named_joints_land_on_the_named_keypoints(service, estimator):
    """Read from the named `fingers` joints (no keypoints_3d), the server's
    pinky tip lands on little_tip and every joint keeps its value."""
    service.semantic_style = "fingers"
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    keypoints = prediction.track.keypoints_C[1]
    served = fakes.fake_hand_keypoints(1)
    np.testing.assert_allclose(keypoints, served)
    assert keypoints[HAND_KEYPOINT_NAMES.index("little_tip")] == \
        pytest.approx(served[20])
    assert keypoints[HAND_KEYPOINT_NAMES.index("thumb_mcp")] == \
        pytest.approx(served[1])


def test_predict_request_follows_the_contract(service, estimator):
    """The body carries the video as BGR np.save bytes in rgb_videob64,
    the intrinsics as [fx, fy, cx, cy] and the documented defaults; the
    health check runs once."""
    estimator.estimate_hand_track(FRAMES, intrinsics=INTRINSICS)
    estimator.estimate_hand_track(FRAMES, intrinsics=INTRINSICS)
    assert len(service.requests_to("health")) == 1
    body = service.requests_to("predict")[0].body
    sent = np.load(io.BytesIO(base64.b64decode(body["rgb_videob64"])),
                   allow_pickle=False)
    np.testing.assert_array_equal(sent, FRAMES[..., ::-1])
    assert sent.dtype == np.uint8
    assert body["camera_intrinsics"] == [60.0, 62.0, 32.0, 24.0]
    assert body["batch_size"] == 8
    assert body["rescale_factor"] == 2.0
    assert body["stride"] == 1
    assert body["max_frames"] == -1
    assert body["persist_outputs"] is False
    assert body["return_mesh_arrays"] is True
    assert body["body_detector"] == "vitdet"
    assert "fps" not in body and "rgb_video_b64" not in body


def test_intrinsics_are_scaled_to_the_frames(service, estimator):
    """Intrinsics of another resolution are scaled to the sent frames."""
    estimator.estimate_hand_track(
        FRAMES, intrinsics=INTRINSICS.scaled_to(2 * WIDTH, 2 * HEIGHT))
    body = service.requests_to("predict")[0].body
    assert body["camera_intrinsics"] == pytest.approx([60.0, 62.0, 32.0,
                                                       24.0])


def test_without_intrinsics_the_service_camera_is_used(service, estimator):
    """Without intrinsics none are sent, and the pixels use the camera the
    service assumed (its K_REAL)."""
    track = estimator.estimate_hand_track(FRAMES)
    body = service.requests_to("predict")[0].body
    assert "camera_intrinsics" not in body
    focal = 0.8 * max(WIDTH, HEIGHT)
    K = np.array([[focal, 0, WIDTH / 2], [0, focal, HEIGHT / 2], [0, 0, 1]])
    np.testing.assert_allclose(track.keypoints_px[0],
                               project(fakes.fake_hand_keypoints(0), K))


def test_majority_handedness_and_lowest_hand_id(service, estimator):
    """The track follows the handedness with more records and, per frame,
    its lowest hand_id."""
    service.hands_for_frame = lambda t: (
        [(1, True), (0, True), (2, False)] if t < 3 else [(5, False)])
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    assert prediction.is_right is True
    assert len(prediction.meshes) == 10
    np.testing.assert_array_equal(prediction.track.valid,
                                  [True, True, True, False])
    np.testing.assert_allclose(prediction.track.keypoints_C[0],
                               fakes.fake_hand_keypoints(0, hand_id=0))
    assert np.isnan(prediction.track.keypoints_C[3]).all()


def test_handedness_tie_goes_right(service, estimator):
    """Equal numbers of left and right records choose the right hand."""
    service.hands_for_frame = lambda t: [(0, t % 2 == 0)]
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    assert prediction.is_right is True
    np.testing.assert_array_equal(prediction.track.valid,
                                  [True, False, True, False])


def test_configured_handedness(service):
    """handedness 'left' follows the left hand even when it is rarer."""
    service.hands_for_frame = lambda t: [(0, True)] + (
        [(1, False)] if t == 2 else [])
    estimator = RemoteHandPoseEstimator(fast_config(service.url,
                                                    handedness="left"))
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    assert prediction.is_right is False
    np.testing.assert_array_equal(prediction.track.valid,
                                  [False, False, True, False])
    np.testing.assert_allclose(
        prediction.track.keypoints_C[2],
        fakes.fake_hand_keypoints(2, hand_id=1, is_right=False))


def test_stride_leaves_skipped_frames_invalid(service):
    """With stride 2 only the processed frames are valid."""
    estimator = RemoteHandPoseEstimator(fast_config(service.url, stride=2))
    track = estimator.estimate_hand_track(FRAMES, intrinsics=INTRINSICS)
    assert service.requests_to("predict")[0].body["stride"] == 2
    np.testing.assert_array_equal(track.valid, [True, False, True, False])


def test_no_hand_is_an_invalid_track_not_an_error(service, estimator):
    """A reply without meshes gives a track with no valid frame."""
    service.hands_for_frame = lambda t: []
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    assert not prediction.track.valid.any()
    assert prediction.is_right is None
    assert np.isnan(prediction.track.keypoints_C).all()


def test_mesh_records_keep_the_mesh(service, estimator):
    """Each record keeps vertices, faces, K and the PnP diagnostics."""
    prediction = estimator.predict(FRAMES, intrinsics=INTRINSICS)
    record = prediction.meshes[0]
    assert record.vertices_C.shape == (10, 3)
    assert record.faces.shape == (4, 3) and record.faces.dtype == np.int32
    np.testing.assert_allclose(record.K, INTRINSICS.matrix())
    assert record.pnp_ok is True
    assert record.pnp_reprojection_error_px == 0.5


def reply_with(meshes, **fields):
    payload = {"ok": True, "num_frames": NUM_FRAMES, "real_meshes": meshes,
               "timing": {}}
    payload.update(fields)
    return json.dumps(payload).encode()


def good_mesh(frame_index=0):
    keypoints = fakes.fake_hand_keypoints(frame_index)
    return {"frame_idx": frame_index, "hand_id": 0, "is_right": True,
            "semantic_xyz": {"keypoints_3d": keypoints.tolist()}}


def test_bad_request_status_is_named(service, estimator):
    """A 400 from /predict gives BackendResponseError with its detail."""
    service.inject("predict", fakes.Fault(
        status=400, body=b'{"detail": "Expected video shape (T,H,W,3)"}'))
    with pytest.raises(BackendResponseError) as info:
        estimator.estimate_hand_track(FRAMES)
    assert info.value.status == 400
    assert "POST /predict" in str(info.value)
    assert "Expected video shape" in str(info.value)


def test_reply_not_ok(service, estimator):
    """ok: false in the reply is an error."""
    service.inject("predict", fakes.Fault(body=reply_with([], ok=False)))
    with pytest.raises(BackendResponseError, match="ok: false"):
        estimator.estimate_hand_track(FRAMES)


def test_reply_without_meshes_field(service, estimator):
    """A reply without real_meshes names the field."""
    service.inject("predict", fakes.Fault(body=b'{"ok": true}'))
    with pytest.raises(BackendResponseError, match="'real_meshes'"):
        estimator.estimate_hand_track(FRAMES)


def test_record_without_keypoints(service, estimator):
    """A record without semantic_xyz names the record and the field."""
    mesh = good_mesh()
    del mesh["semantic_xyz"]
    service.inject("predict", fakes.Fault(body=reply_with([mesh])))
    with pytest.raises(BackendResponseError,
                       match=r"real_meshes\[0\]\.semantic_xyz"):
        estimator.estimate_hand_track(FRAMES)


def test_record_missing_a_named_joint(service, estimator):
    """Without keypoints_3d, a missing joint is named by finger and joint."""
    keypoints = fakes.fake_hand_keypoints(0)
    mesh = good_mesh()
    mesh["semantic_xyz"] = {
        "wrist": keypoints[0].tolist(),
        "fingers": {f: {j: [0.0, 0.0, 0.5] for j in fakes.HAMER_JOINTS}
                    for f in fakes.HAMER_FINGERS}}
    del mesh["semantic_xyz"]["fingers"]["pinky"]["dip"]
    service.inject("predict", fakes.Fault(body=reply_with([mesh])))
    with pytest.raises(BackendResponseError, match=r"fingers\.pinky\.dip"):
        estimator.estimate_hand_track(FRAMES)


def test_keypoints_of_the_wrong_shape(service, estimator):
    """keypoints_3d that is not 21 x 3 is refused."""
    mesh = good_mesh()
    mesh["semantic_xyz"]["keypoints_3d"] = [[0.0, 0.0, 0.5]] * 20
    service.inject("predict", fakes.Fault(body=reply_with([mesh])))
    with pytest.raises(BackendResponseError, match="21 x 3"):
        estimator.estimate_hand_track(FRAMES)


def test_frame_index_out_of_range(service, estimator):
    """A record for a frame that was not sent is refused."""
    service.inject("predict", fakes.Fault(body=reply_with([good_mesh(9)])))
    with pytest.raises(BackendResponseError, match="frame_idx' is 9"):
        estimator.estimate_hand_track(FRAMES)


def test_frame_count_mismatch(service, estimator):
    """num_frames different from what was sent is refused."""
    service.inject("predict", fakes.Fault(body=reply_with([],
                                                          num_frames=2)))
    with pytest.raises(BackendResponseError, match="'num_frames' is 2"):
        estimator.estimate_hand_track(FRAMES)


def test_unhealthy_service(service, estimator):
    """/health answering ok: false stops before /predict."""
    service.health_ok = False
    with pytest.raises(BackendResponseError, match="ok: false"):
        estimator.estimate_hand_track(FRAMES)
    assert service.requests_to("predict") == []


def test_predict_503_is_retried(service, estimator):
    """A 503 on /predict is retried (the service did not take it)."""
    service.inject("predict", fakes.Fault(status=503, times=1))
    track = estimator.estimate_hand_track(FRAMES, intrinsics=INTRINSICS)
    assert track.valid.all()
    assert len(service.requests_to("predict")) == 2


def test_slow_prediction_times_out(service):
    """A /predict slower than the request timeout gives
    BackendTimeoutError, without a second (duplicate) request."""
    estimator = RemoteHandPoseEstimator(fast_config(
        service.url, http=HttpConfig(request_timeout_s=0.2)))
    service.inject("predict", fakes.Fault(delay_s=0.6))
    with pytest.raises(BackendTimeoutError, match="POST /predict"):
        estimator.estimate_hand_track(FRAMES)
    assert len(service.requests_to("predict")) == 1


def test_unreachable_service(service):
    """A stopped service gives BackendUnavailableError."""
    url = service.url
    service.stop()
    estimator = RemoteHandPoseEstimator(fast_config(url))
    with pytest.raises(BackendUnavailableError, match="hand-flow service"):
        estimator.estimate_hand_track(FRAMES)


def test_bad_frames_are_value_errors(estimator):
    """Frames that are not T x H x W x 3 uint8 are a ValueError."""
    with pytest.raises(ValueError, match="frames"):
        estimator.estimate_hand_track(FRAMES.astype(np.float32))


def test_config_rejects_bad_values():
    """The config names a bad handedness, detector or frame limit."""
    with pytest.raises(ValueError, match="handedness"):
        HandFlowServiceConfig(handedness="both")
    with pytest.raises(ValueError, match="body_detector"):
        HandFlowServiceConfig(body_detector="yolo")
    with pytest.raises(ValueError, match="max_frames"):
        HandFlowServiceConfig(max_frames=0)
