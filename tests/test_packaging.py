"""The models and scenario files are found from a checkout and a wheel."""

import os
import subprocess
import sys
import tempfile
import unittest
import zipfile
from pathlib import Path

from novaplan_drake.resources import (
    MODELS_PACKAGE_NAME,
    diagrams_dir,
    find_model,
    models_dir,
)

REPO = Path(__file__).resolve().parents[1]


class TestCheckoutResources(unittest.TestCase):
    def test_checkout_layout(self):
        """In a checkout, models/ and diagrams/ beside the package are used."""
        self.assertEqual(models_dir(), REPO / "models")
        self.assertEqual(diagrams_dir(), REPO / "diagrams")
        self.assertIn(f"<name>{MODELS_PACKAGE_NAME}</name>",
                      (models_dir() / "package.xml").read_text())

    def test_missing_model_is_named(self):
        """find_model names the missing file."""
        with self.assertRaisesRegex(FileNotFoundError, "nothing_here.sdf"):
            find_model("nothing_here.sdf")


class TestWheel(unittest.TestCase):
    def test_wheel_carries_and_finds_resources(self):
        """A built wheel holds the models and scenarios and finds them."""
        with tempfile.TemporaryDirectory() as temp:
            temp = Path(temp)
            subprocess.run(
                [sys.executable, "-m", "pip", "wheel", "--no-deps",
                 "--no-build-isolation", "-q", "-w", str(temp / "dist"),
                 str(REPO)], check=True, timeout=600)
            (wheel,) = (temp / "dist").glob("novaplan_drake-*.whl")
            names = zipfile.ZipFile(wheel).namelist()
            for expected in (
                    "novaplan_drake/_resources/models/package.xml",
                    "novaplan_drake/_resources/models/fr3/fr3.urdf",
                    "novaplan_drake/_resources/diagrams/scenarios.yaml"):
                self.assertIn(expected, names)
            target = temp / "site"
            subprocess.run(
                [sys.executable, "-m", "pip", "install", "--no-deps", "-q",
                 "--target", str(target), str(wheel)], check=True,
                timeout=600)
            # Import from the unpacked wheel, away from the checkout, and
            # build the station from its own files.
            code = ("from novaplan_drake.resources import models_dir;"
                    "from novaplan_drake.scenario import load_scenario;"
                    "from novaplan_drake.station import MakeStation;"
                    "print(models_dir());"
                    "MakeStation(load_scenario(scenario_name='Station'))")
            completed = subprocess.run(
                [sys.executable, "-c", code], cwd=temp, capture_output=True,
                text=True, timeout=300,
                env={**os.environ, "PYTHONPATH": str(target)})
            self.assertEqual(completed.returncode, 0, completed.stderr)
            self.assertIn(str(target / "novaplan_drake" / "_resources"),
                          completed.stdout)


if __name__ == "__main__":
    unittest.main()
