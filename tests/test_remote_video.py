"""Tests of the video-service client against a loopback fake
(novaplan-interop.md section 4)."""

import base64

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform

import fakes_novaplan_services as fakes
from novaplan_drake.backends.protocols import (
    BackendJobFailedError,
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
)
from novaplan_drake.backends.remote.http import HttpConfig
from novaplan_drake.backends.remote.video_service import (
    RemoteVideoGenerator,
    VideoServiceClient,
    VideoServiceConfig,
)
from novaplan_drake.types import Action, CameraIntrinsics, Observation

NUM_FRAMES, WIDTH, HEIGHT = 8, 64, 48
ACTION = Action(text="Put the red block in the bowl.",
                track_object="red block")


def fast_config(url, **overrides) -> VideoServiceConfig:
    settings = dict(
        base_url=url, frames=NUM_FRAMES, fps=16, poll_initial_s=0.001,
        poll_max_s=0.002,
        http=HttpConfig(connect_timeout_s=1.0, request_timeout_s=2.0,
                        max_attempts=3, retry_backoff_s=0.001))
    settings.update(overrides)
    return VideoServiceConfig(**settings)


def make_observation() -> Observation:
    rgb = fakes.synthetic_frames(1, WIDTH, HEIGHT, seed=99)[0]
    return Observation(
        rgb=rgb, depth=np.full((HEIGHT, WIDTH), 0.7, np.float32),
        intrinsics=CameraIntrinsics(WIDTH, HEIGHT, 60.0, 60.0, 32.0, 24.0),
        X_WC=RigidTransform())


@pytest.fixture
def service():
    with fakes.FakeVideoService() as fake:
        yield fake


@pytest.fixture
def generator(service):
    generator = RemoteVideoGenerator(fast_config(service.url))
    yield generator
    generator.close()


def assert_close_video(frames, expected):
    # The MP4 round trip is lossy; flat regions stay within a few levels.
    assert frames.shape == expected.shape
    assert np.mean(np.abs(frames.astype(int) - expected.astype(int))) < 12


def test_image_to_video_rollouts(generator):
    """Full-mode rollouts decode to T x H x W x 3 uint8 RGB with their own
    seeds, the action's prompt and the selection-flow image."""
    videos = generator.generate(make_observation(), ACTION, num_rollouts=2,
                                seed=5)
    assert len(videos) == 2
    for index, video in enumerate(videos):
        seed = 5 + 17 * index
        assert video.seed == seed
        assert video.frames.dtype == np.uint8
        assert video.fps == 16.0
        assert video.prompt == ACTION.text
        assert video.backend == "wan2.2-remote"
        assert len(video.conditioning_frames) == 1
        assert_close_video(video.frames, fakes.synthetic_frames(
            NUM_FRAMES, WIDTH, HEIGHT, seed))
        flow = video.metadata["selection_flow_image"]
        assert flow.shape == (HEIGHT, WIDTH, 3)
        assert flow[0, -1, 0] == (37 * seed + 11) % 256
        assert video.metadata["mode"] == "full"
        assert video.metadata["rollout_index"] == index
        assert video.metadata["batch_failures"] == {}


def test_submit_bodies_follow_the_contract(service, generator):
    """Each rollout is one JobRequest with NovaPlan's fields and defaults,
    its first frame a JPEG of the conditioning image; /health is checked
    once per client."""
    observation = make_observation()
    generator.generate(observation, ACTION, num_rollouts=2, seed=3)
    generator.generate(observation.rgb, ACTION, prompt="custom", seed=4)
    assert len(service.requests_to("health")) == 1
    bodies = [r.body for r in service.requests_to("submit")]
    assert [b["seed"] for b in bodies] == [3, 20, 4]
    first = bodies[0]
    assert first["mode"] == "full"
    assert first["prompt"] == ACTION.text
    assert bodies[2]["prompt"] == "custom"
    assert first["mask_prompt"] == "red block"
    assert first["fast_mode"] is True
    assert (first["frames"], first["fps"]) == (NUM_FRAMES, 16)
    assert (first["width"], first["height"]) == (WIDTH, HEIGHT)
    assert first["num_videos"] == 1
    assert first["sample_solver"] == "euler"
    for absent in ("last_frame_base64", "negative_prompt", "sampling_steps",
                   "guide_scale"):
        assert absent not in first
    jpeg = base64.b64decode(first["first_frame_base64"])
    assert jpeg[:2] == b"\xff\xd8"
    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8),
                                        cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.mean(np.abs(decoded.astype(int)
                          - observation.rgb.astype(int))) < 4


def test_configured_options_are_sent(service):
    """Configured size, sampler overrides and negative prompt reach the
    JobRequest."""
    generator = RemoteVideoGenerator(fast_config(
        service.url, width=32, height=24, negative_prompt="blurry",
        sampling_steps=6, guide_scale=2.5, sample_solver="",
        mask_prompt="the red block", fast_mode=False))
    generator.generate(make_observation(), ACTION)
    (body,) = [r.body for r in service.requests_to("submit")]
    assert (body["width"], body["height"]) == (32, 24)
    assert body["negative_prompt"] == "blurry"
    assert body["sampling_steps"] == 6
    assert body["guide_scale"] == 2.5
    assert body["mask_prompt"] == "the red block"
    assert body["fast_mode"] is False
    assert "sample_solver" not in body


def test_first_last_frame_uses_generate_only_and_binary(service, generator):
    """A last frame makes a generate_only job with last_frame_base64,
    fetched from /result/{id}/binary, with no health check."""
    observation = make_observation()
    target = fakes.synthetic_frames(1, WIDTH, HEIGHT, seed=7)[0]
    (video,) = generator.generate(observation, ACTION, seed=1,
                                  last_frame=target)
    (body,) = [r.body for r in service.requests_to("submit")]
    assert body["mode"] == "generate_only"
    assert "last_frame_base64" in body
    assert "mask_prompt" not in body
    assert service.requests_to("health") == []
    assert len(service.requests_to("result_binary")) == 1
    assert service.requests_to("result_all") == []
    assert len(video.conditioning_frames) == 2
    assert "selection_flow_image" not in video.metadata
    assert_close_video(video.frames, fakes.synthetic_frames(
        NUM_FRAMES, WIDTH, HEIGHT, 1))


def test_multipart_binary_reply_is_split(service):
    """A multipart/mixed /binary reply is split into its MP4 parts."""
    service.binary_videos_per_job = 2
    generator = RemoteVideoGenerator(fast_config(
        service.url, request_selection_flow=False))
    (video,) = generator.generate(make_observation(), ACTION, seed=2)
    assert video.metadata["videos_in_job"] == 2
    assert_close_video(video.frames, fakes.synthetic_frames(
        NUM_FRAMES, WIDTH, HEIGHT, 2))


def test_flow_image_falls_back_to_flow_endpoint(service, generator):
    """Without flow images in /all the client reads /result/{id}/flow."""
    service.flow_images_in_all = False
    (video,) = generator.generate(make_observation(), ACTION)
    assert len(service.requests_to("result_flow")) == 1
    assert video.metadata["selection_flow_image"].shape == (HEIGHT, WIDTH, 3)


def test_full_mode_rollout_without_flow_is_an_error(service, generator):
    """A full-mode rollout with no selection-flow image anywhere is
    dropped, and with none left the call raises naming the image."""
    service.flow_images_in_all = False
    service.serve_flow_endpoint = False
    with pytest.raises(BackendResponseError, match="selection-flow image"):
        generator.generate(make_observation(), ACTION)


def test_stale_contract_is_refused_before_submitting(service, generator):
    """A /health contract_version below 3 is refused and nothing is
    submitted."""
    service.health_reply["contract_version"] = 2
    with pytest.raises(BackendResponseError, match="contract_version 2"):
        generator.generate(make_observation(), ACTION)
    assert service.requests_to("submit") == []


def test_missing_inline_flow_capability_is_refused(service, generator):
    """Full mode needs wan_full_inline_flow; its absence names the field."""
    del service.health_reply["wan_full_inline_flow"]
    with pytest.raises(BackendResponseError, match="wan_full_inline_flow"):
        generator.generate(make_observation(), ACTION)


def test_partial_batch_is_kept_with_its_failures(service, generator):
    """One failed rollout of two leaves the other, and the failure is
    recorded in the survivor's metadata."""
    service.failing_seeds = {10 + 17}
    videos = generator.generate(make_observation(), ACTION, num_rollouts=2,
                                seed=10)
    assert [v.seed for v in videos] == [10]
    failures = videos[0].metadata["batch_failures"]
    assert list(failures) == [1]
    assert "CUDA out of memory" in failures[1]


def test_failed_job_raises_job_failed_error(service, generator):
    """A batch whose jobs all failed raises BackendJobFailedError with the
    service's error text, the service name and the job id."""
    service.failing_seeds = {0}
    with pytest.raises(BackendJobFailedError) as info:
        generator.generate(make_observation(), ACTION)
    message = str(info.value)
    assert "video service" in message
    assert "CUDA out of memory" in message
    assert info.value.job_id is not None and info.value.job_id in message


def test_unknown_job_is_reported_as_lost(service, generator):
    """/status answering not_found (HTTP 200) is an error, not a wait."""
    service.forget_jobs = True
    with pytest.raises(BackendResponseError,
                       match="does not know the job"):
        generator.generate(make_observation(), ACTION)


def test_submit_503_is_retried(service, generator):
    """A 503 on /submit is retried and the rollout still succeeds."""
    service.inject("submit", fakes.Fault(status=503, times=2))
    (video,) = generator.generate(make_observation(), ACTION)
    assert len(service.requests_to("submit")) == 3
    assert video.num_frames == NUM_FRAMES


def test_submit_503_exhausted_is_unavailable(service, generator):
    """A service that keeps answering 503 gives BackendUnavailableError and
    the remaining rollouts are not submitted."""
    service.inject("submit", fakes.Fault(status=503, times=None))
    with pytest.raises(BackendUnavailableError) as info:
        generator.generate(make_observation(), ACTION, num_rollouts=3)
    assert info.value.status == 503
    assert "POST /submit" in str(info.value)
    assert len(service.requests_to("submit")) == 3  # one rollout's attempts


def test_submit_validation_error_names_status(service, generator):
    """A 422 on /submit gives BackendResponseError with status 422 and the
    service's detail."""
    service.inject("submit", fakes.Fault(
        status=422, body=b'{"detail": "first_frame_base64 is required"}',
        times=None))
    with pytest.raises(BackendResponseError) as info:
        generator.generate(make_observation(), ACTION)
    assert info.value.status == 422
    assert "first_frame_base64 is required" in str(info.value)


def test_submit_reply_without_job_id(service, generator):
    """A /submit reply without job_id names the missing field."""
    service.inject("submit", fakes.Fault(body=b'{"queued": true}'))
    with pytest.raises(BackendResponseError, match="'job_id'"):
        generator.generate(make_observation(), ACTION)


def test_malformed_status_reply(service, generator):
    """Malformed JSON from /status is a BackendResponseError."""
    service.inject("status", fakes.Fault(body=b"<html>oops"))
    with pytest.raises(BackendResponseError, match="malformed JSON"):
        generator.generate(make_observation(), ACTION)


def test_status_reply_without_status(service, generator):
    """A /status reply without the status field names it."""
    service.inject("status", fakes.Fault(body=b'{"timing": {}}'))
    with pytest.raises(BackendResponseError, match="'status'"):
        generator.generate(make_observation(), ACTION)


def test_result_entry_without_data(service, generator):
    """A /result/{id}/all video entry without data_base64 names the field
    with its index."""
    service.inject("result_all", fakes.Fault(
        body=b'{"videos": [{"filename": "a.mp4"}], "flow_images": []}'))
    with pytest.raises(BackendResponseError,
                       match=r"videos\[0\]\.data_base64"):
        generator.generate(make_observation(), ACTION)


def test_undecodable_video_is_named(service, generator):
    """A video that OpenCV cannot decode is a BackendResponseError."""
    junk = base64.b64encode(b"not an mp4").decode()
    service.inject("result_all", fakes.Fault(body=(
        '{"videos": [{"data_base64": "%s"}], "flow_images": '
        '[{"data_base64": "%s"}]}' % (junk, base64.b64encode(
            fakes.png_bytes(fakes.flow_image(4, 4))).decode())).encode()))
    with pytest.raises(BackendResponseError, match="cannot decode"):
        generator.generate(make_observation(), ACTION)


def test_slow_status_times_out(service):
    """A /status reply slower than the request timeout gives
    BackendTimeoutError."""
    generator = RemoteVideoGenerator(fast_config(
        service.url, http=HttpConfig(request_timeout_s=0.2,
                                     retry_backoff_s=0.001)))
    service.inject("status", fakes.Fault(delay_s=0.6))
    with pytest.raises(BackendTimeoutError, match="no reply within"):
        generator.generate(make_observation(), ACTION)


def test_job_that_never_finishes_times_out(service):
    """A job still queued after max_wait_s gives BackendTimeoutError."""
    service.status_sequence = ["queued"]
    generator = RemoteVideoGenerator(fast_config(service.url,
                                                 max_wait_s=0.05))
    with pytest.raises(BackendTimeoutError, match="not finished within"):
        generator.generate(make_observation(), ACTION)


def test_unreachable_service(service):
    """A stopped service gives BackendUnavailableError from the health
    check."""
    url = service.url
    service.stop()
    generator = RemoteVideoGenerator(fast_config(url))
    with pytest.raises(BackendUnavailableError, match="GET /health"):
        generator.generate(make_observation(), ACTION)


def test_flow_only_selection_flow(service):
    """flow_only sends the video as base64 MP4 with the mask prompt and
    returns the flow image."""
    client = VideoServiceClient(fast_config(service.url))
    frames = fakes.synthetic_frames(NUM_FRAMES, WIDTH, HEIGHT, seed=4)
    image = client.extract_selection_flow(frames, "red block")
    assert image.shape == (HEIGHT, WIDTH, 3) and image.dtype == np.uint8
    (body,) = [r.body for r in service.requests_to("submit")]
    assert body["mode"] == "flow_only"
    assert body["mask_prompt"] == "red block"
    assert body["num_videos"] == 1
    sent = fakes.decode_mp4_frames(base64.b64decode(body["video_base64"]))
    assert_close_video(sent, frames)
    assert len(service.requests_to("health")) == 1


def test_flow_only_needs_the_capability(service):
    """flow_only is refused when /health says flow_only_available false."""
    service.health_reply["flow_only_available"] = False
    client = VideoServiceClient(fast_config(service.url))
    with pytest.raises(BackendResponseError, match="flow_only_available"):
        client.extract_selection_flow(
            fakes.synthetic_frames(2, WIDTH, HEIGHT), "block")


def test_bad_arguments_are_value_errors(generator):
    """Bad frames or rollout counts are ValueErrors naming the argument."""
    with pytest.raises(ValueError, match="first_frame"):
        generator.generate(np.zeros((4, 4), np.uint8), ACTION)
    with pytest.raises(ValueError, match="num_rollouts"):
        generator.generate(make_observation(), ACTION, num_rollouts=0)
    with pytest.raises(ValueError, match="last_frame"):
        generator.generate(make_observation(), ACTION,
                           last_frame=np.zeros((4, 4, 3), np.float32))


def test_config_rejects_bad_values():
    """The config names an unknown first-last-frame mode and a half-given
    size."""
    with pytest.raises(ValueError, match="first_last_frame_mode"):
        VideoServiceConfig(first_last_frame_mode="flow_only")
    with pytest.raises(ValueError, match="width and height"):
        VideoServiceConfig(width=640)
