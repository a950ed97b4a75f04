"""`novaplan bench grounding`: how exactly the grounding recovers motion.

Videos with known answers, rendered by the twin video model:

- object set (`videos` of them): the twin's scripted mode
  (`render_object_path`) moves one of three textured 5 cm blocks along a
  seeded path, exactly: a static lead-in and tail, a lift of 3-10 cm, a
  turn of up to 90 degrees about the vertical, a tilt of up to 15 degrees
  during the carry, and a set-down 5-15 cm away, 0.42-0.68 m from the
  camera. No hand, so the object flow is what must be used.
- flip set: the same paths, but the block flips over by 90 degrees between
  two adjacent frames (or turns by 60 degrees about the vertical) part way
  through: the switching rule must ask for the hand flow.
- hand set: the twin's own rollouts (a human hand grasps a block and puts
  it on another; clean severity), for the hand flow's fingertip accuracy
  against the twin's true fingertip keypoints (the hand flow is computed
  even where the object flow is chosen);
- push set: the twin's one-finger pushes, grounded as non-prehensile
  steps (the index finger requested), for the same figure.

The scene is diagrams/grounding_bench.yaml (the station with the D455 at
1280x720 looking down at the blocks from 0.45-0.7 m). Every video is
grounded with the embedded perception backends (depth with the default
distortion, labels for segmentation, Lucas-Kanade on the pixels, the
antipodal grasp proposer) and the FR3's control model for the
inverse-kinematics checks, on one thread.

Figures (ground truth is read here, by the benchmark, never by the
grounding):
- ADD at the final frame: the mean distance between the block's model
  points (a 5 x 5 grid on each face) moved by the estimated and by the
  true motion since frame 0; median and 90th percentile over the object
  set (a video whose object flow failed counts as infinitely wrong);
- the rotation error at the final frame (median, degrees);
- the grounded fraction: object-set videos with a valid GroundedMotion;
- the hand flow's fingertip error: per video the median distance between
  the calibrated contact fingertip and the true one over the hand flow's
  frames, then the median over the hand set (and over the push set);
- switching accuracy: the share of videos of the object and flip sets
  whose switching decision is the one they were built to need (the hand
  set's videos could be grounded either way, so they are not counted);
- seconds per video: the median grounding time of the object set (41
  frames, 1280x720, one core), with the time spent in the perception
  backends and in the grounding's own geometry (the rest).
The same figures for the plain object flow (RANSAC + Kabsch on the
chained Lucas-Kanade tracks, before re-anchoring) show what the
re-anchoring buys.
"""

import dataclasses
import math
import os
import platform
import time

import cv2
import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from novaplan_drake.backends.embedded.twin_video import (
    PlantSnapshotSource,
    TwinVideoConfig,
    TwinVideoGenerator,
)
from novaplan_drake.flow_grounding import (
    FlowGroundingConfig,
    GroundingBackends,
    run_grounding,
)
from novaplan_drake.grounding.rigid import inverse_rigid, rotation_angle
from novaplan_drake.imagine import station_observation
from novaplan_drake.scenario import load_scenario
from novaplan_drake.station import MakeArmControlModel, station_plant
from novaplan_drake.types import (
    Action,
    GroundingMode,
    ReferenceVideo,
    fingertip_index,
)

SCENARIO_FILE = "grounding_bench.yaml"
SCENARIO_NAME = "GroundingBench"
BLOCKS = ("block_red", "block_blue", "block_green")
BLOCK_SIZE = 0.0508


def block_model_points(size: float = BLOCK_SIZE, per_side: int = 5):
    """Points on the surface of a cube of `size` about its centre (O)."""
    half = size / 2.0
    grid = np.linspace(-half, half, per_side)
    points = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            for a in grid:
                for b in grid:
                    point = np.empty(3)
                    point[axis] = sign * half
                    point[(axis + 1) % 3] = a
                    point[(axis + 2) % 3] = b
                    points.append(point)
    return np.unique(np.round(np.array(points), 9), axis=0)


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def scripted_block_path(X_WO_start: RigidTransform, camera_position_W,
                        obstacles_W, rng: np.random.Generator,
                        num_frames: int = 41, flip: str = ""):
    """A seeded carry of a block (one pose per frame), see the module notes.

    `flip` "over" turns the block 90 degrees about a horizontal axis
    between two adjacent frames part way through; "yaw" turns it 60
    degrees about the vertical there. The end is checked to lie 0.42-0.68
    m from the camera, on the table and 7 cm clear of the other blocks.
    """
    start = X_WO_start.translation()
    camera = np.asarray(camera_position_W)
    for _ in range(200):
        angle = rng.uniform(0, 2 * np.pi)
        distance = rng.uniform(0.05, 0.15)
        end = start + distance * np.array([np.cos(angle), np.sin(angle), 0])
        range_to_camera = float(np.linalg.norm(end - camera))
        clear = all(np.linalg.norm(end[:2] - np.asarray(o)[:2]) > 0.07
                    for o in obstacles_W)
        if (0.42 <= range_to_camera <= 0.68 and 0.3 <= end[0] <= 0.8
                and -0.35 <= end[1] <= 0.35 and clear):
            break
    lead = int(rng.integers(4, 9))
    tail = int(rng.integers(3, 7))
    moving = num_frames - lead - tail
    yaw = rng.uniform(-np.pi / 2, np.pi / 2)
    lift = rng.uniform(0.03, 0.10)
    tilt_axis = rng.uniform(0, 2 * np.pi)
    tilt = rng.uniform(0.0, math.radians(15.0))
    flip_frame = lead + int(rng.integers(moving // 3, 2 * moving // 3))
    flip_rotation = RotationMatrix()
    if flip == "over":
        axis = rng.integers(0, 2)
        angle = np.pi / 2 * rng.choice([-1.0, 1.0])
        flip_rotation = (RotationMatrix.MakeXRotation(angle) if axis == 0
                         else RotationMatrix.MakeYRotation(angle))
    elif flip == "yaw":
        flip_rotation = RotationMatrix.MakeZRotation(
            math.radians(60.0) * rng.choice([-1.0, 1.0]))
    R_start = X_WO_start.rotation()
    path = []
    for k in range(num_frames):
        s = float(_min_jerk((k - lead) / max(moving - 1, 1)))
        p = (1 - s) * start + s * end
        p = p + [0.0, 0.0, lift * math.sin(math.pi * s)]
        tilt_now = tilt * math.sin(math.pi * s)
        R_tilt = RotationMatrix(RollPitchYaw(
            tilt_now * math.cos(tilt_axis), tilt_now * math.sin(tilt_axis),
            0.0))
        R = RotationMatrix.MakeZRotation(yaw * s) @ R_tilt @ R_start
        if flip and k >= flip_frame:
            # About the block's centre (its frame's origin): turned over,
            # a cube rests on another face at the same height.
            R = R @ flip_rotation
        path.append(RigidTransform(R, p))
    return path, {"lead_in_frames": lead, "tail_frames": tail,
                  "flip_frame": flip_frame if flip else None,
                  "yaw_deg": math.degrees(yaw), "lift_m": lift,
                  "tilt_deg": math.degrees(tilt),
                  "range_to_camera_m": float(np.linalg.norm(end - camera))}


class _Scene:
    """The benchmark's station, observation, twin and arm model."""

    def __init__(self, width: int, height: int, num_frames: int,
                 scenario_text: str = "{}"):
        self.scenario = load_scenario(filename=SCENARIO_FILE,
                                      scenario_name=SCENARIO_NAME,
                                      scenario_text=scenario_text)
        self.station, self.context, self.observation = station_observation(
            self.scenario)
        plant = station_plant(self.station)
        self.plant = plant
        self.plant_context = plant.GetMyContextFromRoot(self.context)
        source = PlantSnapshotSource(plant)
        source.attach(self.context)
        self.twin = TwinVideoGenerator(
            self.scenario.directives, source,
            TwinVideoConfig(width=width, height=height,
                            num_frames=num_frames, severity="clean"))
        self.arm_model = MakeArmControlModel(self.scenario, self.station)

    def block_pose(self, name: str) -> RigidTransform:
        """Ground truth, for the benchmark's paths and answers only."""
        return self.plant.EvalBodyPoseInWorld(
            self.plant_context, self.plant.GetBodyByName(name))


def _final_errors(result, X_WC: RigidTransform, X_WO_true, model_O):
    """(ADD m, rotation error deg) at the final frame, or (inf, inf)."""
    motions = result.object_motions_C
    if motions is None or result.object_estimate is None or (
            not result.object_estimate.valid[-1]):
        return math.inf, math.inf
    return _errors_of(motions[-1], X_WC, X_WO_true, model_O)


def _errors_of(motion_C, X_WC, X_WO_true, model_O):
    X_WC_matrix = X_WC.GetAsMatrix4()
    motion_W = X_WC_matrix @ motion_C @ inverse_rigid(X_WC_matrix)
    X0 = X_WO_true[0].GetAsMatrix4()
    X_end = X_WO_true[-1].GetAsMatrix4()
    true_W = X_end @ inverse_rigid(X0)
    p_W = model_O @ X0[:3, :3].T + X0[:3, 3]
    estimated = p_W @ motion_W[:3, :3].T + motion_W[:3, 3]
    truth = p_W @ true_W[:3, :3].T + true_W[:3, 3]
    add = float(np.mean(np.linalg.norm(estimated - truth, axis=1)))
    rotation = math.degrees(float(rotation_angle(
        motion_W[:3, :3] @ true_W[:3, :3].T)))
    return add, rotation


def _fingertip_error(result, video) -> float:
    """Median distance (m) of the calibrated contact fingertip to the twin's
    true one over the hand flow's frames (nan without a valid hand flow)."""
    hand = result.hand_flow
    if hand is None or not hand.valid:
        return math.nan
    true_C = np.asarray(video.hidden["hand_keypoints_C"])[
        hand.frame_indices, fingertip_index(hand.contact_finger)]
    return float(np.median(np.linalg.norm(hand.X_CH[:, :3, 3] - true_C,
                                          axis=1)))


def _print_hand(label, error, result):
    hand = result.hand_flow
    state = ("none" if hand is None else "valid" if hand.valid
             else hand.rejection_reason)
    print(f"{label}: fingertip error {1000 * error:.1f} mm, hand flow "
          f"{state}, motion valid {result.motion.valid} "
          f"{result.motion.rejection_reason}", flush=True)


def _percentile(values, q):
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return math.nan
    return float(np.percentile(values, q, method="inverted_cdf"))


def _json_number(value):
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        return round(value, 6)
    return value


def run_grounding_benchmark(videos: int = 20, seed: int = 0, *,
                            width: int = 1280, height: int = 720,
                            num_frames: int = 41,
                            flip_videos: int | None = None,
                            hand_videos: int | None = None,
                            push_videos: int | None = None,
                            scenario_text: str = "{}",
                            config: FlowGroundingConfig | None = None,
                            verbose: bool = False) -> dict:
    """Runs the benchmark (module notes) and returns its figures."""
    cv2.setNumThreads(1)
    flip_videos = max(4, videos // 4) if flip_videos is None else flip_videos
    hand_videos = max(4, videos // 4) if hand_videos is None else hand_videos
    push_videos = max(2, videos // 10) if push_videos is None else push_videos
    config = config or FlowGroundingConfig()
    hand_config = dataclasses.replace(config, compute_hand_flow="always")
    scene = _Scene(width, height, num_frames, scenario_text)
    observation = scene.observation
    X_WC = observation.X_WC
    camera_W = X_WC.translation()
    backends = GroundingBackends.embedded(seed)
    model_O = block_model_points()
    rng = np.random.default_rng(seed)
    starts = {name: scene.block_pose(name) for name in BLOCKS}
    next_id = [1]

    def reference(video, action, mode=GroundingMode.AUTO):
        value = ReferenceVideo(id=next_id[0], video=video, action=action,
                               observation=observation, mode=mode)
        next_id[0] += 1
        return value

    def scripted_case(flip: str):
        name = BLOCKS[int(rng.integers(len(BLOCKS)))]
        others = [starts[o].translation() for o in BLOCKS if o != name]
        path, info = scripted_block_path(starts[name], camera_W, others,
                                         rng, num_frames, flip)
        video = scene.twin.render_object_path(observation, name, path,
                                              seed=int(rng.integers(1 << 30)))
        action = Action(text=f"move the {name.replace('_', ' ')}",
                        track_object=name)
        return name, path, info, video, action

    add, rotation, add_flow, rotation_flow = [], [], [], []
    grounded, seconds, backend_seconds, own_seconds = [], [], [], []
    switching = []
    rejections = []
    for index in range(videos):
        name, path, info, video, action = scripted_case("")
        result = run_grounding(reference(video, action), backends, config,
                               arm_model=scene.arm_model)
        motion = result.motion
        error_add, error_rotation = _final_errors(result, X_WC, path,
                                                  model_O)
        add.append(error_add)
        rotation.append(error_rotation)
        if result.flow_motions_C is not None and (
                result.object_estimate.valid[-1]):
            flow_add, flow_rotation = _errors_of(
                result.flow_motions_C[-1], X_WC, path, model_O)
        else:
            flow_add, flow_rotation = math.inf, math.inf
        add_flow.append(flow_add)
        rotation_flow.append(flow_rotation)
        grounded.append(bool(motion.valid))
        if not motion.valid:
            rejections.append(f"video {index}: {motion.rejection_reason}")
        seconds.append(result.seconds.get("total", math.nan))
        backend_seconds.append(result.seconds.get("backends", math.nan))
        own_seconds.append(seconds[-1] - backend_seconds[-1])
        switched = bool(motion.quality.get("switch", {}).get(
            "switch_to_hand", True))
        switching.append(not switched)
        if verbose:
            print(f"object {index} {name}: ADD {1000 * error_add:.2f} mm, "
                  f"rotation {error_rotation:.2f} deg (flow "
                  f"{1000 * flow_add:.2f} mm, {flow_rotation:.2f} deg), "
                  f"valid {motion.valid}, {seconds[-1]:.2f} s "
                  f"{motion.rejection_reason}", flush=True)

    flips = []
    for index in range(flip_videos):
        kind = "over" if index % 2 == 0 else "yaw"
        name, path, info, video, action = scripted_case(kind)
        result = run_grounding(reference(video, action), backends, config,
                               arm_model=scene.arm_model)
        switched = bool(result.motion.quality.get("switch", {}).get(
            "switch_to_hand", False))
        switching.append(switched)
        flips.append(switched)
        if verbose:
            print(f"flip {index} ({kind}) {name}: switch {switched}: "
                  f"{result.motion.quality.get('switch', {}).get('reason')}",
                  flush=True)

    fingertip = []
    hand_grounded = []
    for index in range(hand_videos):
        names = list(rng.permutation(BLOCKS))
        moved, target = names[0], names[1]
        action = Action(
            text=f"put the {moved.replace('_', ' ')} on the "
                 f"{target.replace('_', ' ')}",
            track_object=moved, verb="pick_place", object=moved,
            target=target, relation="on")
        video = scene.twin.generate(observation, action,
                                    seed=int(rng.integers(1 << 30)))[0]
        result = run_grounding(reference(video, action), backends,
                               hand_config, arm_model=scene.arm_model)
        error = _fingertip_error(result, video)
        fingertip.append(error)
        hand_grounded.append(bool(result.motion.valid))
        if verbose:
            _print_hand(f"hand {index} {moved}->{target}", error, result)

    push_fingertip = []
    push_grounded = []
    for index in range(push_videos):
        # Pushes towards the camera: the twin's hand comes from the side
        # opposite the push, which is then behind the block, not in front.
        names = list(rng.permutation(BLOCKS))
        pushed, towards = names[0], names[1]
        if (np.linalg.norm(starts[towards].translation() - camera_W)
                > np.linalg.norm(starts[pushed].translation() - camera_W)):
            pushed, towards = towards, pushed
        action = Action(
            text=f"push the {pushed.replace('_', ' ')} toward the "
                 f"{towards.replace('_', ' ')}",
            track_object=pushed, verb="push", object=pushed, target=towards,
            relation="toward")
        video = scene.twin.generate(observation, action,
                                    seed=int(rng.integers(1 << 30)),
                                    contact_finger="index")[0]
        result = run_grounding(
            reference(video, action, GroundingMode.NON_PREHENSILE),
            backends, config, arm_model=scene.arm_model)
        error = _fingertip_error(result, video)
        push_fingertip.append(error)
        push_grounded.append(bool(result.motion.valid))
        if verbose:
            _print_hand(f"push {index} {pushed}->{towards}", error, result)

    finite_fingertip = [x for x in fingertip if math.isfinite(x)]
    finite_push = [x for x in push_fingertip if math.isfinite(x)]
    figures = {
        "benchmark": "grounding",
        "videos": videos, "flip_videos": flip_videos,
        "hand_videos": hand_videos, "seed": seed,
        "resolution": f"{width}x{height}", "frames": num_frames,
        "median_add_m": _percentile(add, 50),
        "p90_add_m": _percentile(add, 90),
        "median_rotation_error_deg": _percentile(rotation, 50),
        "p90_rotation_error_deg": _percentile(rotation, 90),
        "grounded_fraction": float(np.mean(grounded)),
        "hand_median_fingertip_error_m": (
            float(np.median(finite_fingertip)) if finite_fingertip
            else math.nan),
        "hand_flow_valid_fraction": float(np.mean(
            [math.isfinite(x) for x in fingertip])) if fingertip else None,
        "hand_set_grounded_fraction": (float(np.mean(hand_grounded))
                                       if hand_grounded else None),
        "push_videos": push_videos,
        "push_median_fingertip_error_m": (
            float(np.median(finite_push)) if finite_push else math.nan),
        "push_grounded_fraction": (float(np.mean(push_grounded))
                                   if push_grounded else None),
        "switching_accuracy": float(np.mean(switching)),
        "flip_switch_fraction": (float(np.mean(flips)) if flips else None),
        "seconds_per_video": _percentile(seconds, 50),
        "backend_seconds_per_video": _percentile(backend_seconds, 50),
        "geometry_seconds_per_video": _percentile(own_seconds, 50),
        "flow_only_median_add_m": _percentile(add_flow, 50),
        "flow_only_p90_add_m": _percentile(add_flow, 90),
        "flow_only_median_rotation_error_deg": _percentile(rotation_flow,
                                                           50),
        "rejections": rejections[:10],
        "machine": f"{platform.machine()} {os.cpu_count()} cores, "
                   f"CPython {platform.python_version()}, 1 thread",
        "date": time.strftime("%Y-%m-%d"),
    }
    return {key: _json_number(value) for key, value in figures.items()}
