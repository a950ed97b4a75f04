"""`novaplan bench video`: speed of the embedded twin video model.

Reports seconds per 41-frame rollout at 640x360 and 1280x720 (one process,
hidden channels on: colour, depth and label renders per frame), and
rollouts per second with `workers` processes generating at once (the
throughput when both cores are busy).
"""

import multiprocessing
import os
import platform
import time

from novaplan_drake.backends.embedded import hidden
from novaplan_drake.backends.embedded.twin_video import (
    PlantSnapshotSource,
    TwinVideoConfig,
    TwinVideoGenerator,
)
from novaplan_drake.imagine import station_observation
from novaplan_drake.language import parse_action_text
from novaplan_drake.scenario import load_scenario
from novaplan_drake.station import station_plant

ACTION = "put the red block on the blue block"


def _make(width, height, render_hidden=True):
    scenario = load_scenario(filename="scenarios.yaml",
                             scenario_name="PickPlace")
    station, context, observation = station_observation(scenario)
    source = PlantSnapshotSource(station_plant(station))
    source.attach(context)
    generator = TwinVideoGenerator(
        scenario.directives, source,
        TwinVideoConfig(width=width, height=height, severity="default",
                        render_hidden=render_hidden))
    action = parse_action_text(ACTION, ["block_red", "block_blue"])
    return generator, observation, action, (station, context)


def _seconds_per_rollout(width, height, rollouts, render_hidden=True):
    """(seconds per rollout for the pixels, seconds for its hidden depth
    and labels, which the twin renders when perception first reads them)."""
    generator, observation, action, keep = _make(width, height,
                                                 render_hidden)
    # The first call builds the twin scene and warms the renderer up.
    generator.generate(observation, action, seed=1000)
    start = time.perf_counter()
    videos = generator.generate(observation, action, num_rollouts=rollouts,
                                seed=0)
    pixels = (time.perf_counter() - start) / rollouts
    start = time.perf_counter()
    if render_hidden:
        for video in videos:
            video.hidden[hidden.DEPTH]
    hidden_seconds = (time.perf_counter() - start) / rollouts
    del keep
    return pixels, hidden_seconds


def _worker(arguments):
    width, height, rollouts, seed = arguments
    generator, observation, action, keep = _make(width, height)
    generator.generate(observation, action, seed=1000 + seed)
    start = time.perf_counter()
    generator.generate(observation, action, num_rollouts=rollouts, seed=seed)
    del keep
    return start, time.perf_counter()


def run_video_benchmark(rollouts: int = 4, workers: int = 2) -> dict:
    result = {"benchmark": "video", "backend": "twin", "frames": 41,
              "fps": 16.0, "rollouts_per_measurement": rollouts}
    pixels, hidden_seconds = _seconds_per_rollout(640, 360, rollouts)
    result["seconds_per_rollout_640x360"] = pixels
    result["seconds_hidden_channels_640x360"] = hidden_seconds
    result["seconds_per_grounded_rollout_640x360"] = pixels + hidden_seconds
    pixels, hidden_seconds = _seconds_per_rollout(1280, 720,
                                                  max(rollouts // 2, 1))
    result["seconds_per_rollout_1280x720"] = pixels
    result["seconds_hidden_channels_1280x720"] = hidden_seconds
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers) as pool:
        spans = pool.map(_worker, [(640, 360, rollouts, seed)
                                   for seed in range(workers)])
    begin = min(s for s, _ in spans)
    end = max(e for _, e in spans)
    result["workers"] = workers
    result["rollouts_per_second_640x360_all_workers"] = (
        workers * rollouts / (end - begin))
    result["machine"] = (f"{platform.machine()} {os.cpu_count()} cores, "
                         f"CPython {platform.python_version()}")
    result["date"] = time.strftime("%Y-%m-%d")
    return {key: (round(value, 4) if isinstance(value, float) else value)
            for key, value in result.items()}


