"""Finds the project's models and scenario files, from a checkout or a wheel.

In a checkout (or an editable install) the folders `models/` and `diagrams/`
sit beside the package; a wheel carries copies under
`novaplan_drake/_resources/`. Every lookup goes through this module so that
the two layouts behave the same.
"""

import functools
from pathlib import Path

from pydrake.multibody.parsing import PackageMap, Parser

# The ROS-style package name that model directives use in their URLs
# (package://novaplan_models/...).
MODELS_PACKAGE_NAME = "novaplan_models"

_PACKAGE_DIR = Path(__file__).resolve().parent


def _find_resource_dir(name: str) -> Path:
    candidates = [
        _PACKAGE_DIR / "_resources" / name,  # installed from a wheel
        _PACKAGE_DIR.parent / name,  # a checkout or an editable install
    ]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"Cannot find the '{name}' folder of novaplan_drake; looked in "
        + ", ".join(str(c) for c in candidates)
    )


@functools.cache
def models_dir() -> Path:
    """The folder that holds `package.xml` of the `novaplan_models` package."""
    return _find_resource_dir("models")


@functools.cache
def diagrams_dir() -> Path:
    """The folder that holds the scenario YAML files."""
    return _find_resource_dir("diagrams")


def find_model(relative_path: str) -> Path:
    """Returns the absolute path of a file under `models/`, or raises."""
    path = models_dir() / relative_path
    if not path.exists():
        raise FileNotFoundError(
            f"Model file '{relative_path}' not found under {models_dir()}"
        )
    return path


def find_scenario_file(name_or_path: str) -> Path:
    """Resolves a scenario file given as a path or as a name in `diagrams/`.

    `name_or_path` may be an existing path, or a file name such as
    `scenarios.yaml` (the `.yaml` suffix may be left out) that is looked up in
    the project's `diagrams/` folder.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    for candidate in (
        diagrams_dir() / name_or_path,
        diagrams_dir() / f"{name_or_path}.yaml",
    ):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"Scenario file '{name_or_path}' is neither a file nor a name in "
        f"{diagrams_dir()}"
    )


def configure_parser(parser: Parser) -> Parser:
    """Registers `package://novaplan_models` with a parser's package map.

    Drake's own `package://drake_models` downloads on demand and fails
    offline, so every model the project needs is shipped in its own package.
    """
    package_map: PackageMap = parser.package_map()
    if not package_map.Contains(MODELS_PACKAGE_NAME):
        package_map.AddPackageXml(filename=str(models_dir() / "package.xml"))
    return parser
