"""`novaplan vlm ask`: one contract, asked by hand, with its validated reply.

    novaplan vlm ask --contract action_proposal --image scene.png \\
        [--depth scene_depth.npy] --instruction "Stack the red, green, blue \\
        and yellow blocks in that order from the bottom" [--backend embedded]

The images are wrapped as Observations seen by the scenario's camera (its
intrinsics scaled to the image size, its pose from the scenario's model
directives; PickPlace's scene camera by default); a `--depth` (H x W
float32 metres with NaN holes, or uint16 millimetres, as .npy) belongs to
the `--image` at the same position, and an image without one has no depth.
Which images a contract takes, in order:

    task_structure, action_proposal, task_complete,
    video_prompt_extension                         current
    rollout_score                                  current, imagined final
    transition_verification                        start, current, target
    recovery_policy                                current, target
    rollout_ranking                                current, plus --video
                                                   (mp4 or T x H x W x 3 npy)
                                                   per candidate

The model is the configured one: `--vlm-config` (a VlmConfig YAML file),
else the scenario's `backends.vlm` when the scenario has one, else the
embedded reasoner; `--backend` and `--model` override. The reply printed is
the JSON object the model answered, after the contract's validation
(a failed call prints its reason to stderr and exits 1).
"""

import json
import sys
from pathlib import Path

import numpy as np

ASK_CONTRACT_IMAGES = {
    "task_structure": ("current",),
    "action_proposal": ("current",),
    "task_complete": ("current",),
    "video_prompt_extension": ("current",),
    "rollout_score": ("current", "imagined final"),
    "transition_verification": ("start", "current", "target"),
    "recovery_policy": ("current", "target"),
    "rollout_ranking": ("current",),
}


class AskError(ValueError):
    """A `vlm ask` request that cannot be made (bad files or options)."""


def make_ask_parser():
    """The parser of `novaplan vlm ask` (the main CLI hands it the
    arguments after `vlm ask`, so that building the main parser does not
    import the VLM package)."""
    import argparse
    parser = argparse.ArgumentParser(
        prog="novaplan vlm ask",
        description="Ask one VLM contract about images and print the "
                    "validated JSON reply of the configured model.",
        epilog=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario-file", default="scenarios.yaml",
                        help="the scenario whose camera took the images")
    parser.add_argument("--scenario-name", default="PickPlace")
    parser.add_argument("--scenario-text", default="{}",
                        help="YAML overrides applied after the file")
    add_ask_arguments(parser)
    return parser


def add_ask_arguments(parser) -> None:
    """The options of `novaplan vlm ask` (besides the scenario's)."""
    from novaplan_drake.backends.vlm.protocol import CONTRACT_NAMES
    parser.add_argument("--contract", required=True, choices=CONTRACT_NAMES)
    parser.add_argument("--image", action="append", required=True,
                        metavar="PNG", help="an RGB image; repeat for the "
                                            "contract's images in order")
    parser.add_argument("--depth", action="append", default=[],
                        metavar="NPY", help="depth of the image at the same "
                                            "position (metres, NaN holes)")
    parser.add_argument("--instruction", default="",
                        help="the task, e.g. \"Put each block into the "
                             "container of the matching color.\"")
    parser.add_argument("--action", default="",
                        help="the sub-goal of action-level contracts, e.g. "
                             "\"put the red block on the blue block\"")
    parser.add_argument("--track-object", default="",
                        help="the object the action moves (default: read "
                             "from --action)")
    parser.add_argument("--video", action="append", default=[],
                        help="a candidate rollout (mp4 or npy) for "
                             "rollout_ranking; repeat per candidate")
    parser.add_argument("--num-proposals", type=int, default=2)
    parser.add_argument("--failure-mode", default="misalignment",
                        help="the failed step's failure mode "
                             "(recovery_policy)")
    parser.add_argument("--failure-reason", default="",
                        help="the failed step's reason (recovery_policy)")
    parser.add_argument("--video-backend", default="",
                        help="video_prompt_extension: 'wan' for Chinese")
    parser.add_argument("--camera", default=None,
                        help="the scenario camera that took the images")
    parser.add_argument("--vlm-config", default=None, metavar="YAML",
                        help="a VlmConfig file (backend, openai, embedded)")
    parser.add_argument("--backend", choices=("embedded", "openai"),
                        default=None, help="override the configured backend")
    parser.add_argument("--model", default=None,
                        help="override the OpenAI-compatible model name")
    parser.add_argument("--json", action="store_true",
                        help="print the reply on one line")


def _read_rgb(path: str) -> np.ndarray:
    import cv2
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        if not Path(path).exists():
            raise FileNotFoundError(f"no image file {path}")
        raise AskError(f"cannot read {path} as an image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _read_depth(path: str, shape) -> np.ndarray:
    if not Path(path).exists():
        raise FileNotFoundError(f"no depth file {path}")
    try:
        depth = np.load(path, allow_pickle=False)
    except ValueError as error:
        raise AskError(f"cannot read {path} as a .npy array: {error}") \
            from None
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.shape != tuple(shape):
        raise AskError(f"the depth {path} is {depth.shape[::-1]} (WxH) but "
                       f"its image is {tuple(shape)[::-1]}")
    if depth.dtype == np.uint16:
        depth = np.where(depth > 0, depth / 1000.0, np.nan)
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


def _read_video(path: str) -> np.ndarray:
    if path.endswith(".npy"):
        frames = np.load(path, allow_pickle=False)
    else:
        import cv2
        capture = cv2.VideoCapture(path)
        frames = []
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            frames.append(bgr[:, :, ::-1])
        capture.release()
        if not frames:
            if not Path(path).exists():
                raise FileNotFoundError(f"no video file {path}")
            raise AskError(f"cannot read frames from {path}")
        frames = np.stack(frames)
    if frames.ndim != 4 or frames.shape[3] != 3:
        raise AskError(f"the video {path} must be T x H x W x 3, got "
                       f"{frames.shape}")
    return np.ascontiguousarray(frames.astype(np.uint8))


def scenario_camera(scenario, camera_name=None):
    """(intrinsics, X_WC) of a scenario camera: its calibration, from its
    config and the kinematics of the scenario's model directives at the
    initial arm posture (a plant of its own; no station, no rendering, no
    simulator state)."""
    from pydrake.multibody.parsing import (
        ModelDirectives,
        Parser,
        ProcessModelDirectives,
    )
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.multibody.tree import ScopedName

    from novaplan_drake.resources import configure_parser
    from novaplan_drake.scenario import ScenarioError
    from novaplan_drake.sensors import camera_intrinsics
    if not scenario.cameras:
        raise ScenarioError("the scenario has no camera")
    camera_name = camera_name or next(iter(scenario.cameras))
    if camera_name not in scenario.cameras:
        raise ScenarioError(f"no camera named {camera_name!r}; cameras: "
                            f"{sorted(scenario.cameras)}")
    camera = scenario.cameras[camera_name].camera
    plant = MultibodyPlant(0.0)
    ProcessModelDirectives(ModelDirectives(directives=scenario.directives),
                           plant, configure_parser(Parser(plant)))
    plant.Finalize()
    context = plant.CreateDefaultContext()
    if plant.HasModelInstanceNamed(scenario.arm_model):
        arm = plant.GetModelInstanceByName(scenario.arm_model)
        if len(scenario.initial_arm_positions) == plant.num_positions(arm):
            plant.SetPositions(context, arm,
                               np.asarray(scenario.initial_arm_positions))
    base_frame_name = camera.X_PB.base_frame or "world"
    try:
        if base_frame_name == "world":
            frame = plant.world_frame()
        else:
            scoped = ScopedName.Parse(base_frame_name)
            frame = plant.GetFrameByName(
                scoped.get_element(),
                plant.GetModelInstanceByName(scoped.get_namespace()))
    except Exception as error:
        raise ScenarioError(f"cameras.{camera_name}.camera.X_PB.base_frame: "
                            f"cannot find frame {base_frame_name!r}: "
                            f"{error}") from None
    X_WC = frame.CalcPoseInWorld(context) @ \
        camera.X_PB.GetDeterministicValue()
    return camera_intrinsics(camera), X_WC


def _vlm_config(args, scenario):
    from pydrake.common.yaml import yaml_load_typed

    from novaplan_drake.backends.vlm import VlmConfig
    if args.vlm_config:
        if not Path(args.vlm_config).exists():
            raise FileNotFoundError(f"no VLM config file {args.vlm_config}")
        try:
            config = yaml_load_typed(schema=VlmConfig,
                                     filename=args.vlm_config)
        except RuntimeError as error:
            raise AskError(f"cannot load {args.vlm_config}: {error}") \
                from None
    else:
        configured = getattr(getattr(scenario, "backends", None), "vlm",
                             None)
        config = configured if isinstance(configured, VlmConfig) else \
            VlmConfig(backend="embedded")
    if args.backend:
        config.backend = args.backend
    if args.model:
        config.openai.model = args.model
    return config


def _action(args, names):
    from novaplan_drake.language import parse_action_text
    from novaplan_drake.types import Action
    text = args.action or args.instruction
    if not text:
        raise AskError(f"--contract {args.contract} needs --action (the "
                       f"sub-goal)")
    action = parse_action_text(text, names)
    if args.track_object:
        action = Action(text=action.text, track_object=args.track_object,
                        verb=action.verb, object=action.object,
                        target=action.target, relation=action.relation)
    return action


def main_ask(argv) -> int:
    """`novaplan vlm ask ARGS...`: the exit status (0 reply printed, 1 the
    call failed, 2 a bad request)."""
    from novaplan_drake.backends.vlm.instructions import (
        InstructionParseError,
    )
    from novaplan_drake.language import ActionParseError
    from novaplan_drake.scenario import ScenarioError
    args = make_ask_parser().parse_args(list(argv))
    try:
        return run_ask(args)
    except (AskError, InstructionParseError, ActionParseError,
            ScenarioError, FileNotFoundError) as error:
        print(f"novaplan: error: {error}", file=sys.stderr)
        return 2


def run_ask(args) -> int:
    """Asks the contract and prints the reply; the exit status."""
    from novaplan_drake.backends.vlm import make_vlm
    from novaplan_drake.backends.vlm.instructions import catalogue_names
    from novaplan_drake.backends.vlm.protocol import (
        RolloutCandidate,
        VlmCallError,
    )
    from novaplan_drake.scenario import load_scenario
    from novaplan_drake.types import (
        FailureMode,
        GeneratedVideo,
        Observation,
        Verdict,
    )

    contract = args.contract
    roles = ASK_CONTRACT_IMAGES[contract]
    if len(args.image) != len(roles):
        raise AskError(f"--contract {contract} takes {len(roles)} "
                       f"--image ({', '.join(roles)}), got "
                       f"{len(args.image)}")
    if len(args.depth) > len(args.image):
        raise AskError(f"{len(args.depth)} --depth for {len(args.image)} "
                       f"--image")
    goal_contracts = ("task_structure", "action_proposal", "task_complete",
                      "rollout_score", "rollout_ranking", "recovery_policy")
    if contract in goal_contracts and not (args.instruction or args.action):
        raise AskError(f"--contract {contract} needs --instruction")
    scenario = load_scenario(filename=args.scenario_file,
                             scenario_name=args.scenario_name,
                             scenario_text=args.scenario_text)
    intrinsics, X_WC = scenario_camera(scenario, args.camera)
    observations = []
    for index, path in enumerate(args.image):
        rgb = _read_rgb(path)
        height, width = rgb.shape[:2]
        if index < len(args.depth):
            depth = _read_depth(args.depth[index], (height, width))
        else:
            depth = np.full((height, width), np.nan, np.float32)
        observations.append(Observation(
            rgb=rgb, depth=depth,
            intrinsics=intrinsics.scaled_to(width, height), X_WC=X_WC,
            camera_name=args.camera or next(iter(scenario.cameras))))
    config = _vlm_config(args, scenario)
    try:
        vlm = make_vlm(config)
    except ValueError as error:
        raise AskError(f"cannot make the {config.backend} VLM: {error}") \
            from None
    goal = args.instruction or args.action
    try:
        names = catalogue_names()
        if contract == "task_structure":
            vlm.task_structure(goal, observations[0])
        elif contract == "action_proposal":
            vlm.action_proposal(goal, observations[0],
                                num_proposals=args.num_proposals)
        elif contract == "task_complete":
            vlm.task_complete(goal, observations[0])
        elif contract == "video_prompt_extension":
            vlm.video_prompt_extension(_action(args, names),
                                       observations[0],
                                       video_backend=args.video_backend)
        elif contract == "rollout_score":
            plan = [_action(args, names)] if args.action else []
            vlm.rollout_score(goal, plan, observations[0],
                              observations[1].rgb)
        elif contract == "transition_verification":
            vlm.transition_verification(_action(args, names),
                                        observations[0], observations[1],
                                        observations[2].rgb)
        elif contract == "recovery_policy":
            verdict = Verdict(False, args.failure_reason or
                              "the step failed",
                              FailureMode(args.failure_mode))
            vlm.recovery_policy(goal, _action(args, names), observations[0],
                                observations[1].rgb, verdict)
        elif contract == "rollout_ranking":
            if not args.video:
                raise AskError("--contract rollout_ranking needs at least "
                               "one --video")
            candidates = [RolloutCandidate(i, GeneratedVideo(
                frames=_read_video(path), fps=16.0, prompt="", seed=0,
                backend="file")) for i, path in enumerate(args.video)]
            vlm.rollout_ranking(goal, _action(args, names), observations[0],
                                candidates)
        reply = vlm.last_reply(contract)
    except VlmCallError as error:
        print(f"novaplan: the VLM call failed: {error}", file=sys.stderr)
        return 1
    finally:
        close = getattr(vlm, "close", None)
        if close is not None:
            close()
    if args.json:
        print(json.dumps(reply, sort_keys=True, ensure_ascii=False))
    else:
        print(json.dumps(reply, indent=2, ensure_ascii=False))
    return 0
