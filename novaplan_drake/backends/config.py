"""Which implementation serves each model role: scenario configuration.

Each role's field is a tagged union of config dataclasses; the YAML tag
picks the implementation, e.g.

    backends:
      video: !TwinVideoConfig {severity: hard}
      depth: !ObjectFlowServiceConfig {base_url: "http://gpu-box:7001"}

The remote services' URLs come from the scenario or, when the scenario
keeps the default, from NovaPlan's environment variables
NOVAPLAN_VIDEO_SERVER_URL, NOVAPLAN_OBJECT_FLOW_SERVER_URL and
NOVAPLAN_HAND_FLOW_SERVER_URL.
"""

# ruff: noqa: RUF009

import dataclasses as dc
import os
import typing

from novaplan_drake.backends.embedded.depth_estimator import (
    EmbeddedDepthConfig,
    EmbeddedDepthEstimator,
)
from novaplan_drake.backends.embedded.grasp_proposer import (
    AntipodalGraspConfig,
    AntipodalGraspProposer,
)
from novaplan_drake.backends.embedded.hand_pose import (
    EmbeddedHandPoseConfig,
    EmbeddedHandPoseEstimator,
)
from novaplan_drake.backends.embedded.point_tracker import (
    EmbeddedPointTracker,
    LucasKanadeConfig,
)
from novaplan_drake.backends.embedded.segmenter import (
    EmbeddedSegmenter,
    EmbeddedSegmenterConfig,
)
from novaplan_drake.backends.embedded.twin_video import (
    TwinVideoConfig,
    TwinVideoGenerator,
)
from novaplan_drake.backends.remote.hand_flow_service import (
    HandFlowServiceConfig,
    RemoteHandPoseEstimator,
)
from novaplan_drake.backends.remote.object_flow_service import (
    ObjectFlowServiceConfig,
    RemoteObjectFlowClient,
)
from novaplan_drake.backends.remote.video_service import (
    RemoteVideoGenerator,
    VideoServiceConfig,
)
from novaplan_drake.backends.vlm import VlmConfig, make_vlm

ENVIRONMENT_URLS = {
    VideoServiceConfig: "NOVAPLAN_VIDEO_SERVER_URL",
    ObjectFlowServiceConfig: "NOVAPLAN_OBJECT_FLOW_SERVER_URL",
    HandFlowServiceConfig: "NOVAPLAN_HAND_FLOW_SERVER_URL",
}


@dc.dataclass
class BackendsConfig:
    """The backends of the scenario, one per model role."""

    # The video model: the embedded digital twin, or NovaPlan's video
    # service (Wan / Veo).
    video: typing.Union[TwinVideoConfig, VideoServiceConfig] = dc.field(
        default_factory=TwinVideoConfig)
    # Depth of generated videos (relative; calibrated by the grounding).
    depth: typing.Union[EmbeddedDepthConfig, ObjectFlowServiceConfig] = (
        dc.field(default_factory=EmbeddedDepthConfig))
    # Text prompt -> mask per frame.
    segmenter: typing.Union[EmbeddedSegmenterConfig,
                            ObjectFlowServiceConfig] = dc.field(
        default_factory=EmbeddedSegmenterConfig)
    # 2D point tracks (Lucas-Kanade) or the service's 3D tracks.
    point_tracker: typing.Union[LucasKanadeConfig,
                                ObjectFlowServiceConfig] = dc.field(
        default_factory=LucasKanadeConfig)
    # Frames -> 21 hand keypoints.
    hand: typing.Union[EmbeddedHandPoseConfig, HandFlowServiceConfig] = (
        dc.field(default_factory=EmbeddedHandPoseConfig))
    # Object point cloud -> grasps.
    grasp: AntipodalGraspConfig = dc.field(
        default_factory=AntipodalGraspConfig)
    # The vision-language model (planner, ranker, critic, recovery).
    vlm: VlmConfig = dc.field(
        default_factory=lambda: VlmConfig(backend="embedded"))


def with_environment_url(config):
    """The config with its URL from the environment, if the scenario kept
    the default and the variable is set."""
    variable = ENVIRONMENT_URLS.get(type(config))
    if variable is None:
        return config
    default = type(config)().base_url
    value = os.environ.get(variable)
    if value and config.base_url == default:
        return dc.replace(config, base_url=value)
    return config


def _remote(config):
    config = with_environment_url(config)
    if isinstance(config, VideoServiceConfig):
        return RemoteVideoGenerator(config)
    if isinstance(config, ObjectFlowServiceConfig):
        return RemoteObjectFlowClient(config)
    if isinstance(config, HandFlowServiceConfig):
        return RemoteHandPoseEstimator(config)
    raise TypeError(f"no remote backend for {type(config).__name__}")


def make_video_generator(config: BackendsConfig, directives=(),
                         snapshot_source=None):
    """The video backend; the twin needs the scene's directives and a
    snapshot source (wired by the diagram builder)."""
    if isinstance(config.video, TwinVideoConfig):
        if snapshot_source is None:
            raise ValueError("the twin video model needs a snapshot source")
        return TwinVideoGenerator(directives, snapshot_source, config.video)
    return _remote(config.video)


def make_depth_estimator(config: BackendsConfig):
    if isinstance(config.depth, EmbeddedDepthConfig):
        return EmbeddedDepthEstimator(config.depth)
    return _remote(config.depth)


def make_segmenter(config: BackendsConfig):
    if isinstance(config.segmenter, EmbeddedSegmenterConfig):
        return EmbeddedSegmenter(config.segmenter)
    return _remote(config.segmenter)


def make_point_tracker(config: BackendsConfig):
    if isinstance(config.point_tracker, LucasKanadeConfig):
        return EmbeddedPointTracker(config.point_tracker)
    return _remote(config.point_tracker)


def make_hand_estimator(config: BackendsConfig):
    if isinstance(config.hand, EmbeddedHandPoseConfig):
        return EmbeddedHandPoseEstimator(config.hand)
    return _remote(config.hand)


def make_grasp_proposer(config: BackendsConfig):
    return AntipodalGraspProposer(config.grasp)


def make_vision_language_model(config: BackendsConfig):
    return make_vlm(config.vlm)


def backend_name(config) -> str:
    """A short name of the implementation a role's config selects."""
    if isinstance(config, VlmConfig):
        return f"vlm: {config.backend}"
    names = {
        TwinVideoConfig: "embedded twin video model",
        VideoServiceConfig: "NovaPlan video service",
        EmbeddedDepthConfig: "embedded depth (twin depth, distorted)",
        EmbeddedSegmenterConfig: "embedded segmenter (labels / colour)",
        LucasKanadeConfig: "embedded Lucas-Kanade tracker",
        EmbeddedHandPoseConfig: "embedded hand estimator",
        AntipodalGraspConfig: "antipodal grasp sampler",
        ObjectFlowServiceConfig: "NovaPlan object-flow service",
        HandFlowServiceConfig: "NovaPlan hand-flow service",
    }
    return names.get(type(config), type(config).__name__)


def check_backends(config: BackendsConfig) -> list:
    """For each role: which implementation serves it and whether it answers.

    Embedded backends answer by construction (they are built and
    validated); remote ones are asked over HTTP (health or probe).
    """
    rows = []
    for field in dc.fields(BackendsConfig):
        role_config = getattr(config, field.name)
        row = {"role": field.name, "implementation":
               backend_name(role_config), "answers": True, "detail": ""}
        try:
            if type(role_config) in ENVIRONMENT_URLS:
                resolved = with_environment_url(role_config)
                row["url"] = resolved.base_url
                client = _remote(resolved)
                if hasattr(client, "health"):
                    row["detail"] = str(client.health())
                elif hasattr(client, "probe"):
                    client.probe()
                    row["detail"] = "probe ok"
                elif hasattr(client, "client") and hasattr(client.client,
                                                           "health"):
                    row["detail"] = str(client.client.health())
            elif isinstance(role_config, VlmConfig):
                make_vlm(role_config)
                row["detail"] = "built"
            else:
                validate = getattr(role_config, "validate", None)
                if validate is not None:
                    validate()
                row["detail"] = "embedded (no service)"
        except Exception as error:  # a report, not a crash
            row["answers"] = False
            row["detail"] = f"{type(error).__name__}: {error}"
        rows.append(row)
    return rows
