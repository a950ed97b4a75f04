"""`novaplan bench station`: speed and tracking of the simulated station.

Runs the scripted pick-and-place (1 kHz plant, the scenario's cameras
rendering at their rate) and reports:
  - real_time_factor: simulated seconds per wall second;
  - joint_error_at_rest_rad: the largest |q_desired - q| over the last
    0.25 s, after the arm has come to rest at the end;
  - peak_ee_error_m: the largest distance between the measured TCP (forward
    kinematics of the measured joints) and the scripted TCP path at the same
    time, while the trajectory runs;
  - peak_ee_error_vs_command_m: the same against the commanded joints (the
    controller's share of the error, without the IK's).
"""

import os
import platform
import time

import numpy as np

from novaplan_drake.demos.pick_place import seeded_plan, simulate_pick_place
from novaplan_drake.diff_ik_source import interpolate_pose
from novaplan_drake.scenario import load_scenario


def _tcp_positions(model, q_samples: np.ndarray) -> np.ndarray:
    plant = model.plant
    context = plant.CreateDefaultContext()
    frame = model.tcp_frame()
    positions = []
    for q in q_samples:
        plant.SetPositions(context, q)
        positions.append(plant.CalcRelativeTransform(
            context, plant.world_frame(), frame).translation())
    return np.array(positions)


def run_station_benchmark(*, scenario_file="scenarios.yaml",
                          scenario_name="PickPlace", scenario_text="{}",
                          seed=0) -> dict:
    scenario = load_scenario(filename=scenario_file,
                             scenario_name=scenario_name,
                             scenario_text=scenario_text)
    plan = seeded_plan(seed)
    result, built, simulator = simulate_pick_place(scenario, plan)
    root_context = simulator.get_context()
    model = built.stack.model
    num_joints = model.num_joints
    state_log = built.state_log.FindLog(root_context)
    command_log = built.command_log.FindLog(root_context)
    times = state_log.sample_times()
    q_measured = state_log.data()[:num_joints].T
    q_command = command_log.data().T
    count = min(len(times), len(q_command))
    times, q_measured, q_command = (times[:count], q_measured[:count],
                                    q_command[:count])

    trajectory = built.trajectory
    moving = times <= trajectory.duration
    p_measured = _tcp_positions(model, q_measured[moving])
    p_command = _tcp_positions(model, q_command[moving])
    p_path = np.array([interpolate_pose(trajectory, t).translation()
                       for t in times[moving]])
    rest = times >= times[-1] - 0.25
    cameras = {name: {"width": c.camera.width, "height": c.camera.height,
                      "fps": c.camera.fps}
               for name, c in scenario.cameras.items()}
    return {
        "benchmark": "station",
        "scenario": scenario_name,
        "seed": seed,
        "plant_time_step": scenario.plant_config.time_step,
        "cameras": cameras,
        "pick_place_success": result.success,
        "placement_error_m": result.placement_error_m,
        "sim_seconds": result.sim_seconds,
        "wall_seconds": result.wall_seconds,
        "real_time_factor": result.sim_seconds / result.wall_seconds,
        "joint_error_at_rest_rad": float(np.max(np.abs(
            q_command[rest] - q_measured[rest]))),
        "peak_ee_error_m": float(np.max(np.linalg.norm(
            p_measured - p_path, axis=1))),
        "peak_ee_error_vs_command_m": float(np.max(np.linalg.norm(
            p_measured - p_command, axis=1))),
        "machine": f"{platform.machine()} {os.cpu_count()} cores, "
                   f"{platform.python_implementation()} "
                   f"{platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
    }
