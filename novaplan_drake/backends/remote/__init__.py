"""Clients of NovaPlan's public GPU services, behind the backend protocols.

Each client speaks one service's documented contract
(shared/facts/novaplan-interop.md) and implements the protocols of
novaplan_drake.backends.protocols that the service can serve:

- the video service (Wan 2.2, 127.0.0.1:7000): RemoteVideoGenerator is a
  VideoGenerator (VideoServiceClient speaks the endpoints);
- the object-flow service (MoGe2 + SAM3 + TAPIP3D, 127.0.0.1:7001):
  RemoteObjectFlowClient is a DepthEstimator, a Segmenter and a
  PointTracker3D, all served by one depth job + flow job per video;
- the hand-flow service (HaMeR, 127.0.0.1:8080/predict):
  RemoteHandPoseEstimator is a HandPoseEstimator.

No service serves the 2D PointTracker (the video service's selection flow
is a picture, not numbers) or the GraspProposer. Each client takes a config
dataclass whose fields have defaults, so a scenario YAML can select and
tune it.
"""

from novaplan_drake.backends.remote.hand_flow_service import (
    HandFlowPrediction,
    HandFlowServiceConfig,
    HandMeshRecord,
    RemoteHandPoseEstimator,
)
from novaplan_drake.backends.remote.http import HttpConfig, ServiceHttpClient
from novaplan_drake.backends.remote.object_flow_service import (
    ObjectFlowServiceConfig,
    ObjectFlowServiceResult,
    RemoteObjectFlowClient,
)
from novaplan_drake.backends.remote.video_service import (
    RemoteVideoGenerator,
    VideoServiceClient,
    VideoServiceConfig,
)

__all__ = [
    "HandFlowPrediction",
    "HandFlowServiceConfig",
    "HandMeshRecord",
    "HttpConfig",
    "ObjectFlowServiceConfig",
    "ObjectFlowServiceResult",
    "RemoteHandPoseEstimator",
    "RemoteObjectFlowClient",
    "RemoteVideoGenerator",
    "ServiceHttpClient",
    "VideoServiceClient",
    "VideoServiceConfig",
]
