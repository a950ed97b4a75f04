"""Tests of the object-flow service client against a loopback fake
(novaplan-interop.md section 3)."""

import base64
import io

import numpy as np
import pytest
from pydrake.math import RigidTransform

import fakes_novaplan_services as fakes
from novaplan_drake.backends.protocols import (
    BackendJobFailedError,
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
    DepthResult,
)
from novaplan_drake.backends.remote.http import HttpConfig
from novaplan_drake.backends.remote.object_flow_service import (
    ObjectFlowServiceConfig,
    RemoteObjectFlowClient,
)
from novaplan_drake.types import CameraIntrinsics, Observation

NUM_FRAMES, WIDTH, HEIGHT = 8, 64, 48
FRAMES = fakes.synthetic_frames(NUM_FRAMES, WIDTH, HEIGHT, seed=1)
NUM_POINTS = fakes.FakeObjectFlowService.NUM_POINTS


def fast_config(url, **overrides) -> ObjectFlowServiceConfig:
    settings = dict(
        base_url=url, poll_interval_s=0.001, result_fetch_retry_s=0.001,
        http=HttpConfig(connect_timeout_s=1.0, request_timeout_s=2.0,
                        max_attempts=3, retry_backoff_s=0.001))
    settings.update(overrides)
    return ObjectFlowServiceConfig(**settings)


def make_observation(width=WIDTH, height=HEIGHT) -> Observation:
    depth = np.full((height, width), 0.5, np.float32)
    depth[0, 0] = np.nan  # a sensor hole
    scale = width / WIDTH
    return Observation(
        rgb=np.zeros((height, width, 3), np.uint8), depth=depth,
        intrinsics=CameraIntrinsics(width, height, 60.0 * scale,
                                    60.0 * scale, 32.0 * scale,
                                    24.0 * scale),
        X_WC=RigidTransform())


@pytest.fixture
def service():
    with fakes.FakeObjectFlowService() as fake:
        yield fake


@pytest.fixture
def client(service):
    client = RemoteObjectFlowClient(fast_config(service.url))
    yield client
    client.close()


def routes(service):
    return [r.route for r in service.requests]


def test_track_points_3d_returns_camera_frame_tracks(client):
    """The 3D tracks come back as float32 T x N x 3 metres with bool
    visibility, their query frames, and the service's evaluation."""
    result = client.track_points_3d(FRAMES, object_prompt="red block",
                                    conditioning_observation=make_observation())
    assert result.points_C.shape == (NUM_FRAMES, NUM_POINTS, 3)
    assert result.points_C.dtype == np.float32
    np.testing.assert_allclose(result.points_C,
                               fakes.fake_coords_3d(NUM_FRAMES, NUM_POINTS))
    assert result.visibility.dtype == np.bool_
    assert not result.visibility[-1, 0] and result.visibility[0].all()
    np.testing.assert_array_equal(result.query_frame_indices,
                                  np.zeros(NUM_POINTS, np.int64))
    assert result.metadata["object_flow_evaluation"]["valid"] is True
    assert result.metadata["flow_image"].shape == (HEIGHT, WIDTH, 3)
    flow = result.to_object_flow()
    assert flow.visibility.dtype == np.float32


def test_requests_follow_novaplans_order_and_fields(service, client):
    """Probe, depth job, poll, flow job with depth_source_job_id, poll,
    results; the bodies carry the documented fields and defaults."""
    client.track_points_3d(FRAMES, object_prompt="red block",
                           conditioning_observation=make_observation())
    sequence = routes(service)
    assert sequence[:2] == ["docs", "depth_job"]
    flow_index = sequence.index("flow_job")
    assert set(sequence[2:flow_index]) == {"status"}
    assert sequence[flow_index + 1] == "status"
    assert sequence.count("depth_job") == sequence.count("flow_job") == 1

    (depth_request,) = service.requests_to("depth_job")
    depth_body = depth_request.body
    assert depth_body["task"] == "depth_estimation"
    assert depth_body["intrinsics"] == [60.0, 60.0, 32.0, 24.0]
    assert depth_body["depth_factor"] == 0.001
    assert depth_body["enable_cvd"] is True
    assert depth_body["return_depth_video"] is False
    assert (depth_body["valid_depth_min"], depth_body["valid_depth_max"]) \
        == (0.6, 6.0)
    assert depth_body["min_calib_pixels"] == 500
    assert depth_body["affine_method"] == "ransac"
    assert depth_body["inlier_threshold"] == 0.15
    sent = fakes.decode_mp4_frames(base64.b64decode(
        depth_body["video_mp4_base64"]))
    assert sent.shape == FRAMES.shape
    # The prior is the sensor depth in millimetres, holes as 0.
    prior = service.last_depth_prior
    assert prior.dtype == np.uint16 and prior.shape == (HEIGHT, WIDTH)
    assert prior[0, 0] == 0 and prior[10, 10] == 500

    (flow_request,) = service.requests_to("flow_job")
    flow_body = flow_request.body
    (depth_job_id,) = [job_id for job_id, job in service.jobs.items()
                       if job["task"] == "depth_estimation"]
    assert flow_body["task"] == "flow_extraction"
    assert flow_body["depth_source_job_id"] == depth_job_id
    assert flow_body["start_index"] == 0
    assert "depth_npy_base64" not in flow_body
    assert flow_body["mask_prompt"] == "red block"
    assert flow_body["return_auxiliary_arrays"] is True
    assert flow_body["return_flow_image"] is True
    assert flow_body["query_grid_size"] == 32
    assert flow_body["vis_threshold"] == 0.9
    assert flow_body["resolution_factor"] == 2
    assert flow_body["flow_switch_theta_deg"] == 45.0
    fetched = {r.path.rsplit("/", 1)[1] for r in service.requests_to("result")}
    assert {"coords_3d", "visibilities", "query_points", "depths",
            "intrinsics", "extrinsics", "mask_orig", "mask_scaled",
            "flow"} == fetched


def test_intrinsics_are_scaled_to_the_video_grid(service, client):
    """An observation at another resolution has its intrinsics scaled to
    the video's pixel grid before they are sent."""
    client.track_points_3d(FRAMES, object_prompt="block",
                           conditioning_observation=make_observation(128, 96))
    for route in ("depth_job", "flow_job"):
        (request,) = service.requests_to(route)
        # Pixel centres scale as (c + 0.5) s - 0.5 (CameraIntrinsics).
        assert request.body["intrinsics"] == [60.0, 60.0, 31.75, 23.75]


def test_one_service_run_serves_all_three_roles(service, client):
    """Tracks, depth and masks of one video and prompt cost one depth job
    and one flow job."""
    observation = make_observation()
    client.track_points_3d(FRAMES, object_prompt="red block",
                           conditioning_observation=observation)
    depth = client.estimate_depth(FRAMES,
                                  conditioning_observation=observation)
    masks = client.segment(FRAMES, "red block",
                           conditioning_observation=observation)
    assert len(service.requests_to("depth_job")) == 1
    assert len(service.requests_to("flow_job")) == 1

    assert depth.is_metric
    assert depth.depth.shape == (NUM_FRAMES, HEIGHT // 2, WIDTH // 2)
    assert np.isnan(depth.depth[0, 0, 0])  # the service's 0 is a hole
    assert depth.depth[0, 5, 5] == pytest.approx(0.5)
    assert (depth.intrinsics.width, depth.intrinsics.height) == (32, 24)
    assert depth.intrinsics.fx == pytest.approx(30.0)

    assert masks.masks.shape == (NUM_FRAMES, HEIGHT, WIDTH)
    assert masks.masks.dtype == np.bool_
    assert masks.masks[:, 10, 10].all() and not masks.masks[:, 40, 60].any()
    assert masks.prompt == "red block"


def test_a_new_prompt_reuses_the_depth_job(service, client):
    """Segmenting a second object of the same video runs a second flow job
    on the first depth job."""
    observation = make_observation()
    client.segment(FRAMES, "red block", conditioning_observation=observation)
    client.segment(FRAMES, "bowl", conditioning_observation=observation)
    assert len(service.requests_to("depth_job")) == 1
    flow_bodies = [r.body for r in service.requests_to("flow_job")]
    assert [b["mask_prompt"] for b in flow_bodies] == ["red block", "bowl"]
    assert flow_bodies[0]["depth_source_job_id"] == \
        flow_bodies[1]["depth_source_job_id"]


def test_depth_alone_uses_the_configured_prompt(service, client):
    """estimate_depth without an earlier run asks the flow job for the
    depth_role_mask_prompt."""
    client.estimate_depth(FRAMES, conditioning_observation=make_observation())
    (request,) = service.requests_to("flow_job")
    assert request.body["mask_prompt"] == "object"


def test_service_depth_is_reused_by_job_id(service, client):
    """A DepthResult from this service makes the next flow job reuse its
    depth job instead of uploading depth."""
    observation = make_observation()
    depth = client.estimate_depth(FRAMES,
                                  conditioning_observation=observation)
    client.track_points_3d(FRAMES, object_prompt="red block",
                           conditioning_observation=observation, depth=depth)
    assert len(service.requests_to("depth_job")) == 1
    second = service.requests_to("flow_job")[1].body
    assert second["depth_source_job_id"] == \
        depth.metadata["object_flow_depth_job_id"]


def test_own_metric_depth_is_uploaded(service, client):
    """Metric depth from elsewhere travels as depth_npy_base64 (scale 1.0),
    resized to the video grid with holes as 0, and no depth job runs."""
    depth_values = np.full((NUM_FRAMES, HEIGHT // 2, WIDTH // 2), 0.8,
                           np.float32)
    depth_values[:, 0, 0] = np.nan
    depth = DepthResult(depth=depth_values, is_metric=True)
    client.track_points_3d(FRAMES, object_prompt="red block",
                           conditioning_observation=make_observation(),
                           depth=depth)
    assert service.requests_to("depth_job") == []
    (request,) = service.requests_to("flow_job")
    assert "depth_source_job_id" not in request.body
    assert request.body["depth_scale"] == 1.0
    uploaded = service.last_uploaded_depth
    assert uploaded.shape == (NUM_FRAMES, HEIGHT, WIDTH)
    assert uploaded.dtype == np.float32
    assert uploaded[0, 0, 0] == 0.0 and uploaded[0, 10, 10] == \
        pytest.approx(0.8)


def test_relative_depth_is_refused(client):
    """Relative depth cannot feed the service's metric lifting."""
    depth = DepthResult(depth=np.ones((NUM_FRAMES, 4, 4), np.float32),
                        is_metric=False)
    with pytest.raises(ValueError, match="must be metric"):
        client.track_points_3d(FRAMES, object_prompt="block",
                               conditioning_observation=make_observation(),
                               depth=depth)


def test_explicit_query_points_are_refused(client):
    """The service picks its own queries; explicit ones are a ValueError
    naming the argument."""
    with pytest.raises(ValueError, match="query_points_px"):
        client.track_points_3d(FRAMES, object_prompt="block",
                               conditioning_observation=make_observation(),
                               query_points_px=np.zeros((3, 2)))


def test_conditioning_observation_is_required(client):
    """Depth and segmentation name the missing conditioning observation."""
    with pytest.raises(ValueError, match="conditioning_observation"):
        client.segment(FRAMES, "block")
    with pytest.raises(ValueError, match="conditioning_observation"):
        client.estimate_depth(FRAMES)


def test_failed_depth_job(service, client):
    """A failed depth job raises BackendJobFailedError with the service's
    error text and the job id."""
    service.failing_tasks["depth_estimation"] = \
        "calibration failed: 12 pixels < min_calib_pixels 500"
    with pytest.raises(BackendJobFailedError) as info:
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())
    message = str(info.value)
    assert "object-flow service" in message
    assert "min_calib_pixels" in message
    assert info.value.job_id in message
    assert service.requests_to("flow_job") == []


def test_failed_flow_job(service, client):
    """A failed flow job raises BackendJobFailedError with its error."""
    service.failing_tasks["flow_extraction"] = "SAM3 found no 'unicorn'"
    with pytest.raises(BackendJobFailedError, match="SAM3 found no"):
        client.segment(FRAMES, "unicorn",
                       conditioning_observation=make_observation())


def test_lost_depth_cache_reruns_the_depth_job_once(service, client):
    """After a service restart loses the cached depth, the client runs the
    depth job again once instead of failing."""
    observation = make_observation()
    client.segment(FRAMES, "red block", conditioning_observation=observation)
    service.forget_depth_cache()
    masks = client.segment(FRAMES, "bowl",
                           conditioning_observation=observation)
    assert masks.prompt == "bowl"
    assert len(service.requests_to("depth_job")) == 2
    assert len(service.requests_to("flow_job")) == 3


def test_unknown_job_is_a_404_error(service, client):
    """/status answering 404 gives BackendResponseError with the status and
    the service's detail."""
    service.inject("status", fakes.Fault(
        status=404, body=b'{"detail": "Job not found"}'))
    with pytest.raises(BackendResponseError) as info:
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())
    assert info.value.status == 404
    assert "Job not found" in str(info.value)
    assert info.value.job_id is not None


def test_missing_required_result_is_retried_then_named(service, client):
    """A missing visibilities result is fetched result_fetch_attempts
    times, then named in the error."""
    service.omitted_results = {"visibilities"}
    with pytest.raises(BackendResponseError, match="'visibilities'"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())
    fetches = [r for r in service.requests_to("result")
               if r.path.endswith("/visibilities")]
    assert len(fetches) == 4


def test_absent_auxiliary_arrays_are_not_fetched(service, client):
    """An auxiliary array the status does not flag is not requested, and a
    role that needs it names it."""
    service.omitted_results = {"mask_orig"}
    observation = make_observation()
    tracks = client.track_points_3d(FRAMES, object_prompt="block",
                                    conditioning_observation=observation)
    assert tracks.points_C.shape[0] == NUM_FRAMES
    assert not any(r.path.endswith("/mask_orig")
                   for r in service.requests_to("result"))
    with pytest.raises(BackendResponseError, match="mask_orig"):
        client.segment(FRAMES, "block", conditioning_observation=observation)


def test_malformed_npy_is_named(service, client):
    """Bytes that are not .npy give BackendResponseError naming the
    result."""
    service.result_overrides = {"coords_3d": b"garbage bytes"}
    with pytest.raises(BackendResponseError,
                       match="'coords_3d'.*not a .npy"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_pickled_npy_is_refused(service, client):
    """An object array (which would need pickle) is refused."""
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    service.result_overrides = {"coords_3d": buffer.getvalue()}
    with pytest.raises(BackendResponseError, match="coords_3d"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_mismatched_visibility_shape_is_named(service, client):
    """Visibilities that do not match coords_3d's T x N are refused."""
    service.result_overrides = {"visibilities": fakes.npy(
        np.ones((NUM_POINTS, NUM_FRAMES), bool))}
    with pytest.raises(BackendResponseError, match="'visibilities' has shape"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_float_visibility_is_thresholded(service, client):
    """Numeric visibilities are read with the pipeline's 0.5 rule."""
    values = np.full((NUM_FRAMES, NUM_POINTS), 0.9, np.float32)
    values[2, 3] = 0.2
    service.result_overrides = {"visibilities": fakes.npy(values)}
    tracks = client.track_points_3d(FRAMES, object_prompt="block",
                                    conditioning_observation=make_observation())
    assert tracks.visibility.dtype == np.bool_
    assert not tracks.visibility[2, 3] and tracks.visibility.sum() == \
        values.size - 1


def test_validation_error_is_named(service, client):
    """A 422 from a job submission gives the status and FastAPI's detail."""
    service.inject("flow_job", fakes.Fault(
        status=422, body=b'{"detail": [{"msg": "provide exactly one depth '
                         b'source"}]}'))
    with pytest.raises(BackendResponseError) as info:
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())
    assert info.value.status == 422
    assert "exactly one depth source" in str(info.value)
    assert "POST /jobs/flow_extraction" in str(info.value)


def test_docs_probe_accepts_404(service, client):
    """The /docs probe accepts a 404 (docs disabled) as reachable."""
    service.docs_status = 404
    tracks = client.track_points_3d(FRAMES, object_prompt="block",
                                    conditioning_observation=make_observation())
    assert tracks.points_C.shape[1] == NUM_POINTS


def test_submit_503_is_retried(service, client):
    """A 503 on a job submission is retried."""
    service.inject("depth_job", fakes.Fault(status=503, times=1))
    client.segment(FRAMES, "block", conditioning_observation=make_observation())
    assert len(service.requests_to("depth_job")) == 2


def test_unreachable_service(service):
    """A stopped service gives BackendUnavailableError from the probe."""
    url = service.url
    service.stop()
    client = RemoteObjectFlowClient(fast_config(url))
    with pytest.raises(BackendUnavailableError, match="GET /docs"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_slow_status_times_out(service):
    """A /status reply slower than the request timeout gives
    BackendTimeoutError."""
    client = RemoteObjectFlowClient(fast_config(
        service.url, http=HttpConfig(request_timeout_s=0.2)))
    service.inject("status", fakes.Fault(delay_s=0.6))
    with pytest.raises(BackendTimeoutError, match="GET /status"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_job_that_never_finishes_times_out(service):
    """A job queued beyond max_wait_s gives BackendTimeoutError."""
    service.polls_before_done = 10 ** 9
    client = RemoteObjectFlowClient(fast_config(service.url,
                                                max_wait_s=0.05))
    with pytest.raises(BackendTimeoutError, match="not finished within"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())


def test_config_rejects_bad_values():
    """The config names a bad affine method and an empty depth band."""
    with pytest.raises(ValueError, match="affine_method"):
        ObjectFlowServiceConfig(affine_method="median")
    with pytest.raises(ValueError, match="valid_depth_min_m"):
        ObjectFlowServiceConfig(valid_depth_min_m=2.0, valid_depth_max_m=1.0)


def test_auxiliary_array_of_the_wrong_shape_is_named(service, client):
    """query_points that do not match the N tracked points are refused."""
    service.result_overrides = {"query_points": fakes.npy(
        np.zeros((NUM_POINTS + 1, 4), np.float32))}
    with pytest.raises(BackendResponseError,
                       match=r"'query_points' has shape \(7, 4\)"):
        client.segment(FRAMES, "block",
                       conditioning_observation=make_observation())
