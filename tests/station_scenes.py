"""Rendered test scenes: the PickPlace station holding given models.

Each object is (name, xyz[, yaw_deg or (roll, pitch, yaw) degrees]) placed
by default_free_body_pose;
the model is package://novaplan_models/scene/<name>.sdf (blocks have their
origin at their centre, NovaFlow's objects at the centre of their bottom
face).
"""

import numpy as np

from novaplan_drake.imagine import station_observation
from novaplan_drake.scenario import load_scenario


def _model(name, xyz, yaw_deg=0.0):
    rpy = [0.0, 0.0, float(yaw_deg)] if np.isscalar(yaw_deg) else [
        float(v) for v in yaw_deg]
    pose = (f"{{translation: {[float(v) for v in xyz]}, rotation: !Rpy "
            f"{{deg: {rpy}}}}}")
    return (f"- add_model: {{name: {name}, file: package://novaplan_models/"
            f"scene/{name}.sdf, default_free_body_pose: {{{name}: {pose}}}}}"
            f"\n")


def scenario_with(objects):
    """PickPlace with exactly these objects: (name, xyz[, yaw_deg])."""
    text = ("directives:\n- add_directives: {file: package://"
            "novaplan_models/station.dmd.yaml}\n"
            + "".join(_model(*o) for o in objects))
    return load_scenario(filename="scenarios.yaml",
                         scenario_name="PickPlace", scenario_text=text)


def render(objects):
    """The station camera's Observation of `scenario_with(objects)`."""
    return station_observation(scenario_with(objects))[2]


def render_task(task, poses, seed=0):
    """The task camera's Observation of `task`'s scene for `seed`, with the
    bodies in `poses` ({name: X_WO}) moved there instead."""
    return station_observation(task.load_scenario(),
                               poses={**task.initial_poses(seed),
                                      **poses})[2]
