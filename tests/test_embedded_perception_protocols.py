"""The embedded perception backends against their role protocols, and their
configs against the scenario YAML loader."""

import inspect
import unittest

from pydrake.common.yaml import yaml_load_typed

from novaplan_drake.backends.embedded import perception
from novaplan_drake.backends.protocols import (
    DepthEstimator, GraspProposer, HandPoseEstimator, PointTracker,
    PointTracker3D, Segmenter)

ROLES = {
    perception.EmbeddedDepthEstimator: DepthEstimator,
    perception.EmbeddedSegmenter: Segmenter,
    perception.EmbeddedPointTracker: PointTracker,
    perception.EmbeddedPointTracker3D: PointTracker3D,
    perception.EmbeddedHandPoseEstimator: HandPoseEstimator,
    perception.AntipodalGraspProposer: GraspProposer,
}
ALL_ROLES = set(ROLES.values())


def protocol_methods(protocol):
    return [name for name, value in vars(protocol).items()
            if callable(value) and not name.startswith("_")]


class ProtocolConformanceTest(unittest.TestCase):

    def test_each_backend_is_exactly_its_role(self):
        """Each backend is an instance of its role's protocol and of no
        other perception role."""
        for backend_class, role in ROLES.items():
            backend = backend_class()
            for protocol in ALL_ROLES:
                self.assertEqual(isinstance(backend, protocol),
                                 protocol is role,
                                 (backend_class.__name__, protocol.__name__))

    def test_signatures_match_the_protocols(self):
        """The methods take the protocol's parameters by the same names and
        kinds, so embedded and remote backends are interchangeable."""
        for backend_class, role in ROLES.items():
            for method in protocol_methods(role):
                expected = inspect.signature(getattr(role, method))
                actual = inspect.signature(getattr(backend_class, method))
                self.assertEqual(
                    [(p.name, p.kind) for p in actual.parameters.values()],
                    [(p.name, p.kind) for p in expected.parameters.values()],
                    (backend_class.__name__, method))


class ConfigYamlTest(unittest.TestCase):

    def test_configs_load_from_yaml_with_defaults(self):
        """Every config loads from an empty YAML mapping (its defaults) and
        from overrides, including nested configs and lists."""
        for schema in (perception.EmbeddedDepthConfig,
                       perception.EmbeddedSegmenterConfig,
                       perception.LucasKanadeConfig,
                       perception.EmbeddedPointTracker3DConfig,
                       perception.EmbeddedHandPoseConfig,
                       perception.AntipodalGraspConfig):
            self.assertEqual(yaml_load_typed(schema=schema, data="{}"),
                             schema())
        tracker = yaml_load_typed(
            schema=perception.EmbeddedPointTracker3DConfig,
            data="lucas_kanade: {window_size_px: 15}\n"
                 "segmenter: {erosion_px: 2}\n")
        self.assertEqual(tracker.lucas_kanade.window_size_px, 15)
        self.assertEqual(tracker.segmenter.erosion_px, 2)
        grasp = yaml_load_typed(schema=perception.AntipodalGraspConfig,
                                data="preferred_approach_W: [1, 0, 0]")
        self.assertEqual(grasp.preferred_approach_W, [1.0, 0.0, 0.0])

    def test_unknown_yaml_keys_are_errors(self):
        """A misspelt key is refused by the loader."""
        with self.assertRaises(RuntimeError):
            yaml_load_typed(schema=perception.EmbeddedDepthConfig,
                            data="scale_mn: 0.5")

    def test_invalid_yaml_values_are_caught_by_validate(self):
        """Values set by the loader are checked when a backend is made."""
        config = yaml_load_typed(schema=perception.EmbeddedSegmenterConfig,
                                 data="mode: sam")
        with self.assertRaisesRegex(ValueError, "mode"):
            perception.EmbeddedSegmenter(config)


if __name__ == "__main__":
    unittest.main()
