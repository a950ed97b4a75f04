"""Which implementation serves each model role: scenario configuration.

Each role's field is a tagged union of config dataclasses; the tag picks
the implementation (`video: !TwinVideoConfig {...}` or
`video: !VideoServiceConfig {base_url: ...}`).
"""

# ruff: noqa: RUF009

import dataclasses as dc
import typing

from novaplan_drake.backends.embedded.twin_video import TwinVideoConfig
from novaplan_drake.backends.remote.video_service import VideoServiceConfig


@dc.dataclass
class BackendsConfig:
    """The backends of the scenario, one per model role."""

    # The video model: the embedded digital twin, or NovaPlan's video
    # service (Wan / Veo).
    video: typing.Union[TwinVideoConfig, VideoServiceConfig] = dc.field(
        default_factory=TwinVideoConfig)


def backend_name(config) -> str:
    """A short name of the implementation a role's config selects."""
    return {TwinVideoConfig: "twin",
            VideoServiceConfig: "remote video service"}.get(
        type(config), type(config).__name__)
