"""The honesty boundary (shared/DESIGN.md section 5), enforced by imports.

Only the embedded twin video model and the benchmark's success predicates
may read simulator ground truth. The stage systems above the station (the
planner, the grounding, the motion source, the controllers) and the model
backends (perception, the VLM) must not import the station's plant access,
the twin's snapshot, or the tasks' predicates, nor read the artifacts a
twin rollout records for tests.
"""

import ast
import unittest
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "novaplan_drake"

# Modules that must stay on the honest side.
GUARDED = [
    "planner.py", "flow_grounding.py", "motion_source.py", "controllers.py",
    "diff_ik_source.py", "language.py", "types.py", "grounding",
    "backends/vlm", "backends/protocols.py", "backends/remote",
    "backends/embedded/depth_estimator.py",
    "backends/embedded/segmenter.py", "backends/embedded/point_tracker.py",
    "backends/embedded/hand_pose.py", "backends/embedded/grasp_proposer.py",
    "planning", "safety.py", "visualization.py", "run_recorder.py",
    "video_io.py",
]

FORBIDDEN_MODULES = (
    "novaplan_drake.station", "novaplan_drake.tasks",
    "novaplan_drake.backends.embedded.twin_video", "novaplan_drake.bench",
    "novaplan_drake.demos", "novaplan_drake.imagine",
)
FORBIDDEN_NAMES = {"station_plant", "PlantSnapshotSource", "SceneSnapshot",
                   "get_task"}
FORBIDDEN_STRINGS = {"artifacts", "moved_object"}


def guarded_files():
    for entry in GUARDED:
        path = PACKAGE / entry
        if path.is_dir():
            yield from sorted(path.rglob("*.py"))
        elif path.exists():
            yield path


class TestHonestyBoundary(unittest.TestCase):
    def test_guarded_modules_exist(self):
        """The check looks at real files (the list is not stale)."""
        files = list(guarded_files())
        self.assertGreater(len(files), 15)
        self.assertIn(PACKAGE / "planner.py", files)

    def test_no_ground_truth_imports(self):
        """No guarded module imports ground-truth access."""
        offenders = []
        for path in guarded_files():
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module] + [
                        f"{node.module}.{alias.name}" for alias in node.names]
                for name in names:
                    if name.startswith(FORBIDDEN_MODULES):
                        offenders.append(f"{path.name}: imports {name}")
                if isinstance(node, ast.Name) and node.id in FORBIDDEN_NAMES:
                    offenders.append(f"{path.name}: uses {node.id}")
                if (isinstance(node, ast.Constant)
                        and node.value in FORBIDDEN_STRINGS):
                    offenders.append(f"{path.name}: reads "
                                     f"metadata[{node.value!r}]")
        self.assertEqual(offenders, [])


if __name__ == "__main__":
    unittest.main()
