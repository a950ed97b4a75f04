"""`novaplan bench tracks`: recorded grounded motions replayed through the
differential IK with the arm a perfect follower."""

import json
import pathlib

import numpy as np
from pydrake.math import RigidTransform

from novaplan_drake.bench.tracks import find_tracks, run_tracks_benchmark
from novaplan_drake.cli import main

DATA = pathlib.Path(__file__).parent / "data"


def _record(folder, run, motion_id, times, X_WE, valid=True):
    step = folder / "runs" / run / "step_000"
    step.mkdir(parents=True, exist_ok=True)
    (step.parent / "run.json").write_text(json.dumps({"task": "hang_mug"}))
    np.savez(step / f"grounded_motion_{motion_id}.npz", times=times,
             X_WE=X_WE, valid=np.array(valid), source=np.array("object"),
             gripper_times=np.zeros(0), gripper_openings=np.zeros(0))


def _recorded_folder(tmp_path):
    carry = np.load(DATA / "hang_mug_seed7_carry.npz")
    _record(tmp_path, "hang_mug_novaplan_default_7", 1, carry["times"],
            carry["X_WE"])
    # A track that runs 1.2 m out along x from the carry's first pose:
    # beyond the arm's reach.
    X_start = RigidTransform(carry["X_WE"][0])
    times = np.linspace(0.0, 3.0, 31)
    far = [RigidTransform(X_start.rotation(), X_start.translation()
                          + [1.2 * t / 3.0, 0.0, 0.0]).GetAsMatrix4()
           for t in times]
    _record(tmp_path, "hang_mug_novaflow_default_3", 2, times, np.array(far))
    # A rejected motion is not replayed; nor a file outside a run folder.
    _record(tmp_path, "hang_mug_novaflow_default_4", 3, carry["times"],
            carry["X_WE"], valid=False)
    np.savez(tmp_path / "grounded_motion_9.npz", times=carry["times"])
    return tmp_path


def test_recorded_tracks_are_replayed_and_the_unreachable_one_named(
        tmp_path):
    folder = _recorded_folder(tmp_path)
    assert [task for task, _ in find_tracks([folder])] == ["hang_mug"] * 3
    result = run_tracks_benchmark([folder])
    assert result["tracks"] == 2 and result["done"] == 1
    (failed,) = result["failed"]
    assert "hang_mug_novaflow_default_3" in failed["track"]
    assert failed["status"] == "failed"
    assert "unreachable" in failed["reason"]
    (carry,) = [row for row in result["rows"] if row["status"] == "done"]
    assert carry["peak_lag_m"] < 0.005
    assert 0 < carry["peak_joint_speed"] < 4.3


def test_the_command_prints_json(tmp_path, capsys):
    folder = _recorded_folder(tmp_path)
    assert main(["bench", "tracks", str(folder), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["tracks"] == 2 and printed["done"] == 1
    assert "rows" not in printed
