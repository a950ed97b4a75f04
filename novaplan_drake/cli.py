"""The `novaplan` command line.

    novaplan demo pick-place [--headless] [--seed N] [--record F] [--json]
    novaplan imagine --action TEXT [--rollouts N] --out DIR
    novaplan bench station [--json]
    novaplan bench grounding [--videos 20] [--seed 0] [--json]
    novaplan bench tasks --task all --method novaplan,novaflow --out DIR
    novaplan bench report DIR [--json]
    novaplan station run --scenario-file F --scenario-name N
    novaplan vlm ask --contract NAME --image PNG [--depth NPY] \
        --instruction TEXT
    novaplan handoff --run-dir RUN [--observation-dir OBS] --scenario FILE

Every subcommand that produces a result prints it as one JSON object on the
last line with --json, so scripts and benchmarks can read it.
"""

import argparse
import json
import logging
import sys


def _add_scenario_arguments(parser, default_name):
    parser.add_argument("--scenario-file", default="scenarios.yaml",
                        help="a scenario YAML file, or a file name in the "
                             "project's diagrams/ folder")
    parser.add_argument("--scenario-name", default=default_name,
                        help="the named scenario in the file")
    parser.add_argument("--scenario-text", default="{}",
                        help="YAML overrides applied after the file, e.g. "
                             "'{random_seed: 3}'")


def _print_result(result: dict, as_json: bool):
    if as_json:
        print(json.dumps(result, sort_keys=True))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")


def _demo_pick_place(args) -> int:
    from novaplan_drake.demos.pick_place import main_pick_place
    result = main_pick_place(scenario_file=args.scenario_file,
                             scenario_name=args.scenario_name,
                             scenario_text=args.scenario_text,
                             seed=args.seed, headless=args.headless,
                             record=args.record)
    _print_result(result.as_dict(), args.json)
    return 0 if result.success else 1


def _demo_task(args) -> int:
    from novaplan_drake.episode import run_episode
    result = run_episode(task_name=args.task, method=args.method,
                         seed=args.seed, severity=args.severity,
                         run_dir=args.run_dir, record=args.record,
                         headless=args.headless, progress=True)
    _print_result(result, args.json)
    return 0 if result["success"] else 1


def _bench_station(args) -> int:
    from novaplan_drake.bench.station import run_station_benchmark
    result = run_station_benchmark(scenario_file=args.scenario_file,
                                   scenario_name=args.scenario_name,
                                   scenario_text=args.scenario_text,
                                   seed=args.seed)
    _print_result(result, args.json)
    return 0


def _bench_video(args) -> int:
    from novaplan_drake.bench.video import run_video_benchmark
    _print_result(run_video_benchmark(rollouts=args.rollouts,
                                      workers=args.workers), args.json)
    return 0


def _bench_grounding(args) -> int:
    from novaplan_drake.bench.grounding import run_grounding_benchmark
    _print_result(run_grounding_benchmark(videos=args.videos, seed=args.seed,
                                          verbose=args.verbose), args.json)
    return 0


def _bench_tracks(args) -> int:
    from novaplan_drake.bench.tracks import run_tracks_benchmark
    result = run_tracks_benchmark(args.folders)
    if not args.rows:
        result = {key: value for key, value in result.items()
                  if key != "rows"}
    _print_result(result, args.json)
    return 0


def _bench_tasks(args) -> int:
    from novaplan_drake.bench.tasks import run_bench_tasks_command
    return run_bench_tasks_command(args)


def _bench_report(args) -> int:
    from novaplan_drake.bench.report import run_bench_report_command
    return run_bench_report_command(args)


def _station_run(args) -> int:
    from novaplan_drake.station_runner import run_station
    result = run_station(scenario_file=args.scenario_file,
                         scenario_name=args.scenario_name,
                         scenario_text=args.scenario_text,
                         graphviz=args.graphviz)
    _print_result(result, args.json)
    return 0


def _imagine(args) -> int:
    from novaplan_drake.imagine import run_imagine
    run_imagine(scenario_file=args.scenario_file,
                scenario_name=args.scenario_name,
                scenario_text=args.scenario_text, action_text=args.action,
                rollouts=args.rollouts, out=args.out, seed=args.seed,
                severity=args.severity)
    return 0


def _backends_check(args) -> int:
    from novaplan_drake.backends.config import check_backends
    from novaplan_drake.scenario import load_scenario
    scenario = load_scenario(filename=args.scenario_file,
                             scenario_name=args.scenario_name,
                             scenario_text=args.scenario_text)
    rows = check_backends(scenario.backends)
    if args.json:
        print(json.dumps(rows, sort_keys=True))
    else:
        for row in rows:
            state = "ok  " if row["answers"] else "DOWN"
            url = f" {row['url']}" if "url" in row else ""
            print(f"{state} {row['role']:<14} {row['implementation']}{url}"
                  f"  {row['detail']}")
    return 0 if all(row["answers"] for row in rows) else 1


def _handoff(args) -> int:
    from novaplan_drake.handoff import run_handoff_command
    return run_handoff_command(args)


_HANDOFF_DESCRIPTION = """\
Act as the external system (the robot side) of NovaPlan's online execution
context (shared/facts/novaplan-interop.md sections 1-2). At start-up it
captures the camera and writes NovaPlan's input sample
(<SAMPLE>/step_001/start.png, start_depth.png in uint16 millimetres,
config.json with the intrinsics fx, fy, cx, cy and depth_scale). It then
polls RUN/step_*/observation_request*.json (normal and recovery requests);
for each awaiting request it checks the relative_ee_transforms file against
the request's SHA-256, maps the camera-frame deltas to the robot base with
the camera pose (X_WE[k] = X_WC delta[k] X_CW X_WE[k-1]), grasps the
track object first when execution_step.json says object flow (colour
segmentation of the track object's name, the top-scored reachable
antipodal grasp, the gripper closed before the motion and opened after
it), executes the motion through the Drake diagram (simulation by default,
the FR3 over LCM with a hardware scenario), then writes rgb.png, depth.npy
(float32 metres), config.json and last, atomically, READY echoing the
request_id into the request's write_bundle_to (OBS/<observation_id>/). A
request that cannot be executed (missing or mismatched transforms, a bad
field, no reachable grasp) is answered with the unchanged observation and
READY status "not_executed" plus the reason (--on-error skip leaves it
unanswered); a request without a usable request_id is logged. Run NovaPlan
with the options printed on the first line (--input_frame, --sample_root,
--output_dir RUN, --observation_dir OBS, --observation_wait_seconds)."""


def _vlm_ask(args) -> int:
    from novaplan_drake.backends.vlm.ask import main_ask
    return main_ask(args.ask_arguments)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="novaplan",
        description="NovaPlan and NovaFlow as one Drake systems diagram.")
    parser.add_argument("--log-level", default="WARNING",
                        help="Python logging level (default WARNING)")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser(
        "demo", help="run a task episode (default: four-layer block "
                     "stacking with NovaPlan on the embedded backends), or "
                     "a named demonstration")
    demo.add_argument("--task", default="stacking",
                      help="the task (see novaplan_drake.tasks)")
    demo.add_argument("--method", default="novaplan",
                      choices=["novaplan", "novaflow",
                               "novaplan-no-hand-flow",
                               "novaplan-no-recovery", "novaplan-greedy"],
                      help="the method or ablation (default novaplan)")
    demo.add_argument("--seed", type=int, default=0,
                      help="seed of the scene and every model call")
    demo.add_argument("--severity", choices=["clean", "default", "hard"],
                      help="the twin video model's artifact severity")
    demo.add_argument("--headless", action="store_true",
                      help="no live Meshcat; run as fast as possible")
    demo.add_argument("--record", metavar="HTML",
                      help="save a standalone Meshcat replay here")
    demo.add_argument("--run-dir", help="where to write the run directory "
                                        "(default runs/<task>_<method>_<seed>)")
    demo.add_argument("--json", action="store_true",
                      help="print the result as one JSON line")
    demo.set_defaults(handler=_demo_task)
    demos = demo.add_subparsers(dest="demo", required=False)
    pick_place = demos.add_parser(
        "pick-place", help="a scripted pick-and-place of one block through "
                           "the differential-IK source, the impedance "
                           "controller and the plant")
    _add_scenario_arguments(pick_place, "PickPlace")
    pick_place.add_argument("--seed", type=int, default=0,
                            help="seed of the block's start and goal")
    pick_place.add_argument("--headless", action="store_true",
                            help="no live Meshcat; run as fast as possible")
    pick_place.add_argument("--record", metavar="HTML",
                            help="save a standalone Meshcat replay here")
    pick_place.add_argument("--json", action="store_true",
                            help="print the result as one JSON line")
    pick_place.set_defaults(handler=_demo_pick_place)

    imagine = commands.add_parser(
        "imagine", help="render video rollouts of one action with the "
                        "scenario's video backend (mp4 + contact sheet)")
    _add_scenario_arguments(imagine, "PickPlace")
    imagine.add_argument("--action", required=True,
                         help='e.g. "put the red block on the blue block"')
    imagine.add_argument("--rollouts", type=int, default=4)
    imagine.add_argument("--seed", type=int, default=0)
    imagine.add_argument("--severity", choices=["clean", "default", "hard"],
                         help="override the twin's artifact severity")
    imagine.add_argument("--out", required=True, help="output folder")
    imagine.set_defaults(handler=_imagine)

    backends = commands.add_parser(
        "backends", help="the model backends of a scenario")
    backend_commands = backends.add_subparsers(dest="backends",
                                               required=True)
    check = backend_commands.add_parser(
        "check", help="which implementation serves each role, and whether "
                      "it answers")
    _add_scenario_arguments(check, "PickPlace")
    check.add_argument("--json", action="store_true")
    check.set_defaults(handler=_backends_check)

    bench = commands.add_parser("bench", help="run a benchmark")
    benches = bench.add_subparsers(dest="bench", required=True)
    station = benches.add_parser(
        "station", help="real-time factor and tracking errors of the "
                        "station during the pick-and-place")
    _add_scenario_arguments(station, "PickPlace")
    station.add_argument("--seed", type=int, default=0)
    station.add_argument("--json", action="store_true")
    station.set_defaults(handler=_bench_station)

    video = benches.add_parser(
        "video", help="seconds per twin rollout (640x360, 1280x720) and "
                      "rollouts per second with several worker processes")
    video.add_argument("--rollouts", type=int, default=4)
    video.add_argument("--workers", type=int, default=2)
    video.add_argument("--json", action="store_true")
    video.set_defaults(handler=_bench_video)

    grounding = benches.add_parser(
        "grounding", help="accuracy of the grounding on twin videos with "
                          "known motion (ADD, rotation, fingertip error, "
                          "switching, seconds per 1280x720 video)")
    grounding.add_argument("--videos", type=int, default=20,
                           help="scripted object-flow videos (a quarter as "
                                "many flip and hand videos, at least 4)")
    grounding.add_argument("--seed", type=int, default=0)
    grounding.add_argument("--verbose", action="store_true",
                           help="a line per video while it runs")
    grounding.add_argument("--json", action="store_true")
    grounding.set_defaults(handler=_bench_grounding)

    tracks = benches.add_parser(
        "tracks", help="replay recorded grounded motions (bench tasks "
                       "--record folders) through the differential IK, the "
                       "arm a perfect follower: which are followed")
    tracks.add_argument("folders", nargs="+")
    tracks.add_argument("--rows", action="store_true",
                        help="every track's row, not just the failures")
    tracks.add_argument("--json", action="store_true")
    tracks.set_defaults(handler=_bench_tracks)

    # The task benchmark (docs in novaplan_drake/bench/tasks.py, report.py).
    from novaplan_drake.bench.report import add_bench_report_arguments
    from novaplan_drake.bench.tasks import add_bench_tasks_arguments
    bench_tasks = benches.add_parser(
        "tasks", help="run the episode grid (task x method x severity x "
                      "trial) in parallel into --out; resumable")
    add_bench_tasks_arguments(bench_tasks)
    bench_tasks.set_defaults(handler=_bench_tasks)
    bench_report = benches.add_parser(
        "report", help="tables (Wilson intervals), CSV and figures of a "
                       "bench tasks folder")
    add_bench_report_arguments(bench_report)
    bench_report.set_defaults(handler=_bench_report)

    station_command = commands.add_parser(
        "station", help="build and run the station alone")
    station_commands = station_command.add_subparsers(dest="station",
                                                      required=True)
    run = station_commands.add_parser(
        "run", help="simulate the station for the scenario's "
                    "simulation_duration (as Drake's hardware_sim does)")
    _add_scenario_arguments(run, "Station")
    run.add_argument("--graphviz", metavar="FILE",
                     help="write the diagram's Graphviz here")
    run.add_argument("--json", action="store_true")
    run.set_defaults(handler=_station_run)

    handoff = commands.add_parser(
        "handoff", help="be NovaPlan's robot side: serve its observation "
                        "requests by executing them in the diagram",
        description=_HANDOFF_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    handoff.add_argument("--run-dir", required=True, metavar="RUN",
                         help="NovaPlan's --output_dir (RUN)")
    handoff.add_argument("--observation-dir", metavar="OBS",
                         help="NovaPlan's --observation_dir (default "
                              "RUN/external_observations)")
    handoff.add_argument("--scenario", default="scenarios.yaml",
                         metavar="FILE",
                         help="a scenario YAML file or a name in diagrams/ "
                              "(hardware.yaml: the real FR3)")
    handoff.add_argument("--scenario-name",
                         help="the scenario in the file (default PickPlace "
                              "if defined, else the file's first)")
    handoff.add_argument("--scenario-text", default="{}",
                         help="YAML overrides applied after the file")
    handoff.add_argument("--sample-root",
                         help="where to write the initial sample (default "
                              "RUN/handoff_sample)")
    handoff.add_argument("--camera", help="the camera to observe with "
                                          "(default the scenario's first)")
    handoff.add_argument("--poll-seconds", type=float, default=0.25)
    handoff.add_argument("--fps", type=float, default=16.0,
                         help="NovaPlan's --fps: frame index / fps is time")
    handoff.add_argument("--on-error", choices=["answer", "skip"],
                         default="answer")
    handoff.add_argument("--max-request-age", type=float, metavar="S",
                         help="skip awaiting requests older than this")
    handoff.add_argument("--max-requests", type=int,
                         help="exit after answering this many requests")
    handoff.add_argument("--exit-after-idle", type=float, metavar="S",
                         help="exit after this long without a request")
    handoff.set_defaults(handler=_handoff)

    vlm = commands.add_parser(
        "vlm", help="try the vision-language model role by hand")
    vlm_commands = vlm.add_subparsers(dest="vlm", required=True)
    # `vlm ask` parses its own options (novaplan vlm ask --help), so that
    # building this parser does not import the VLM package: no prefix
    # characters here hands every argument after `ask` to it.
    ask = vlm_commands.add_parser(
        "ask", add_help=False, prefix_chars="\0",
        help="ask one VLM contract (e.g. action_proposal) about images and "
             "print the validated JSON reply of the configured model")
    ask.add_argument("ask_arguments", nargs=argparse.REMAINDER)
    ask.set_defaults(handler=_vlm_ask)
    return parser


def main(argv=None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(levelname)s %(name)s: %(message)s")
    from novaplan_drake.language import ActionParseError
    from novaplan_drake.tasks import TaskError
    from novaplan_drake.scenario import ScenarioError
    try:
        return args.handler(args)
    except (ScenarioError, FileNotFoundError, ActionParseError,
            TaskError) as error:
        print(f"novaplan: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
