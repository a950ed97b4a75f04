"""Replays recorded grounded motions through the differential-IK source.

`novaplan bench tracks FOLDER...` finds every `grounded_motion_<id>.npz`
under the folders (a `bench tasks --record` output's `runs/`, or one run's
folder), starts the arm at the full-IK solution of the track's first pose
(from the FR3's ready posture) and runs DifferentialIkTrajectorySource on
it with the arm a perfect follower (the measured state is the command):
which tracks the IK follows to their end, the peak lag, the peak joint
speed and the command's peak joint acceleration. The task is read from
the run folder's run.json; its scenario gives the arm's model. No contact, no controller: this isolates the IK
from the arm's dynamics, so a change to the IK can be checked on the
benchmark's own paths in minutes instead of hours of episodes.
"""

import json
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform


def find_tracks(folders) -> list:
    """(task, path) of every recorded track under `folders`, sorted; the
    task from the run.json of the episode's run folder (tracks outside one
    are skipped)."""
    found, tasks = [], {}
    for folder in folders:
        for path in sorted(Path(folder).rglob("grounded_motion_*.npz")):
            run = next((p for p in path.parents
                        if (p / "run.json").is_file()), None)
            if run is None:
                continue
            if run not in tasks:
                tasks[run] = json.loads((run / "run.json").read_text())[
                    "task"]
            found.append((tasks[run], path))
    return found


def replay_track(model, times, X_WE, config=None, max_seconds=60.0):
    """The differential-IK source on one track, the arm following exactly.

    Returns a dict: status ("done", "failed", "no_ik" when the first pose
    has no IK solution), reason, peak_lag_m, peak_joint_speed,
    peak_joint_acceleration, seconds (simulated), time_behind_s.
    """
    from novaplan_drake.diff_ik_source import (
        DifferentialIkConfig, DifferentialIkTrajectorySource, StepCommand,
        solve_pose_ik)
    from novaplan_drake.scenario import FR3_Q_READY
    from novaplan_drake.types import MotionStatus, PoseTrajectory
    config = config or DifferentialIkConfig()
    trajectory = PoseTrajectory(
        id=1, times=np.asarray(times, dtype=float),
        X_WE=tuple(RigidTransform(np.asarray(X)) for X in X_WE))
    q_start = solve_pose_ik(model, trajectory.X_WE[0],
                            np.asarray(FR3_Q_READY, dtype=float))
    if q_start is None:
        return {"status": "no_ik", "reason": "no IK solution for the first "
                                              "pose"}
    source = DifferentialIkTrajectorySource(model, config)
    context = source.CreateDefaultContext()
    num_joints = model.num_joints

    def measure(q):
        source.GetInputPort("robot_state").FixValue(
            context, np.concatenate([q, np.zeros(num_joints)]))

    measure(q_start)
    source.GetInputPort("step_command").FixValue(
        context, [float(StepCommand.EXECUTE)])
    source.GetInputPort("trajectory").FixValue(context, trajectory)
    source.ExecuteInitializationEvents(context)
    peak_speed = peak_acceleration = 0.0
    while context.get_time() < max_seconds:
        measure(source.GetOutputPort("q_desired").Eval(context))
        scratch = context.Clone()
        source.CalcForcedUnrestrictedUpdate(
            context=context, state=scratch.get_mutable_state())
        context.SetTimeStateAndParametersFrom(scratch)
        context.SetTime(context.get_time() + config.period)
        tracking = source.GetOutputPort("tracking").Eval(context)
        if tracking.v.size:
            peak_speed = max(peak_speed, float(np.max(np.abs(tracking.v))))
            if tracking.v_previous.size:
                peak_acceleration = max(peak_acceleration, float(np.max(
                    np.abs(tracking.v - tracking.v_previous))
                    / config.period))
        if tracking.status in (MotionStatus.DONE, MotionStatus.FAILED):
            break
    status = {MotionStatus.DONE: "done",
              MotionStatus.FAILED: "failed"}.get(tracking.status, "timeout")
    return {"status": status, "reason": tracking.reason,
            "peak_lag_m": float(tracking.peak_pose_error),
            "peak_joint_speed": peak_speed,
            "peak_joint_acceleration": peak_acceleration,
            "seconds": float(context.get_time()),
            "time_behind_s": float(getattr(tracking, "time_behind", 0.0))}


def run_tracks_benchmark(folders) -> dict:
    """Every recorded track under `folders` replayed (see the module)."""
    from novaplan_drake.station import MakeArmControlModel, MakeStation
    from novaplan_drake.tasks import get_task
    models, rows = {}, []
    for task, path in find_tracks(folders):
        with np.load(path) as data:
            if not bool(data["valid"]) or data["times"].size < 2:
                continue
            times, X_WE = data["times"], data["X_WE"]
        if task not in models:
            scenario = get_task(task).load_scenario()
            models[task] = MakeArmControlModel(scenario,
                                               MakeStation(scenario))
        rows.append({"track": str(path), "task": task,
                     **replay_track(models[task], times, X_WE)})
    done = sum(row["status"] == "done" for row in rows)
    return {"tracks": len(rows), "done": done,
            "failed": [row for row in rows if row["status"] != "done"],
            "rows": rows}
