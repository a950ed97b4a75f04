"""`novaplan imagine`: renders rollouts of one action, for a user to look at.

    novaplan imagine --scenario-name PickPlace \\
        --action "put the red block on the blue block" --rollouts 4 --out DIR

Builds the scenario's station at its initial state, takes the camera's
observation, and asks the scenario's video backend (the embedded twin by
default) for the rollouts. Writes each rollout as `rollout_<i>.mp4`, a
contact sheet `contact_sheet.png` (a row of frames per rollout), and prints
one JSON line per rollout (seed, artifacts drawn, seconds).
"""

import json
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import Simulator

from novaplan_drake.backends.embedded.twin_video import (
    PlantSnapshotSource,
    TwinVideoGenerator,
    observation_from_station,
)
from novaplan_drake.language import parse_action_text
from novaplan_drake.scenario import ScenarioError, load_scenario
from novaplan_drake.sensors import camera_intrinsics
from novaplan_drake.station import MakeStation, station_plant
from novaplan_drake.video_io import write_mp4


def contact_sheet(videos, frames_per_row: int = 6,
                  tile_width: int = 320) -> np.ndarray:
    """A grid: one row per video, evenly spaced frames from first to last."""
    rows = []
    for video in videos:
        count = video.num_frames
        indices = np.linspace(0, count - 1, frames_per_row).round().astype(
            int)
        height = int(round(video.frames.shape[1] * tile_width
                           / video.frames.shape[2]))
        tiles = [cv2.resize(video.frames[i], (tile_width, height),
                            interpolation=cv2.INTER_AREA) for i in indices]
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def station_observation(scenario, camera_name=None, poses=None):
    """The station at its initial state: (station, context, observation).

    `poses` ({free body name: X_WO}) moves those bodies before the camera
    takes its first frame (a seeded task scene, a hand-made test state).
    """
    if not scenario.cameras:
        raise ScenarioError("the scenario has no camera to imagine from")
    camera_name = camera_name or next(iter(scenario.cameras))
    if camera_name not in scenario.cameras:
        raise ScenarioError(f"no camera named {camera_name!r}; cameras: "
                            f"{sorted(scenario.cameras)}")
    station = MakeStation(scenario)
    context = station.CreateDefaultContext()
    if station.HasInputPort(f"{scenario.arm_model}.actuation"):
        station.GetInputPort(f"{scenario.arm_model}.actuation").FixValue(
            context, np.zeros(station.GetInputPort(
                f"{scenario.arm_model}.actuation").size()))
    if station.HasInputPort("gripper.position"):
        station.GetInputPort("gripper.position").FixValue(
            context, [scenario.initial_gripper_opening])
    if poses:
        plant = station_plant(station)
        plant_context = plant.GetMyMutableContextFromRoot(context)
        for name, X_WO in poses.items():
            plant.SetFreeBodyPose(plant_context, plant.GetBodyByName(name),
                                  X_WO)
    # One tiny step so the camera's zero-order holds take their first frame.
    Simulator(station, context).AdvanceTo(1e-3)
    intrinsics = camera_intrinsics(scenario.cameras[camera_name].camera)
    observation = observation_from_station(station, context, camera_name,
                                           intrinsics)
    return station, context, observation


def run_imagine(*, scenario_file, scenario_name, scenario_text, action_text,
                rollouts, out, seed=0, severity=None):
    scenario = load_scenario(filename=scenario_file,
                             scenario_name=scenario_name,
                             scenario_text=scenario_text)
    station, context, observation = station_observation(scenario)
    source = PlantSnapshotSource(station_plant(station))
    source.attach(context)
    config = scenario.backends.video
    if severity is not None:
        config.severity = severity
    generator = TwinVideoGenerator(scenario.directives, source, config)
    plant = station_plant(station)
    object_names = [name for name in _free_object_names(plant)]
    action = parse_action_text(action_text, object_names)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    videos = generator.generate(observation, action, num_rollouts=rollouts,
                                seed=seed)
    lines = []
    for index, video in enumerate(videos):
        write_mp4(out / f"rollout_{index}.mp4", video.frames, video.fps)
        lines.append({"rollout": index, "seed": video.seed,
                      "artifacts": video.metadata["artifacts"],
                      "seconds": round(video.metadata["seconds"], 3),
                      "frames": video.num_frames,
                      "width": int(video.frames.shape[2]),
                      "height": int(video.frames.shape[1]),
                      "file": str(out / f"rollout_{index}.mp4")})
    sheet = contact_sheet(videos)
    cv2.imwrite(str(out / "contact_sheet.png"),
                cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    for line in lines:
        print(json.dumps(line, sort_keys=True))
    return lines


def _free_object_names(plant):
    from pydrake.multibody.tree import ModelInstanceIndex
    names = []
    for index in range(plant.num_model_instances()):
        instance = ModelInstanceIndex(index)
        bodies = plant.GetBodyIndices(instance)
        if len(bodies) == 1 and plant.get_body(
                bodies[0]).is_floating_base_body():
            names.append(plant.GetModelInstanceName(instance))
    return names
