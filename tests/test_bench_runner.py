"""The task benchmark's runner: grid, executors, crash safety and resume.

The episodes here are fakes (module-level functions below, so that worker
processes can import them): they sleep briefly and return results that
depend only on their key, so runs can be compared across executors.
"""

import fcntl
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

import novaplan_drake
from novaplan_drake.bench.tasks import (
    EPISODES_FILE,
    META_FILE,
    METHODS,
    TORN_FILE,
    BenchError,
    EpisodeKey,
    EpisodeLog,
    episode_grid,
    read_episode_records,
    run_benchmark,
)

TESTS_DIR = Path(__file__).resolve().parent
REPOSITORY = TESTS_DIR.parent

# The fields that depend on when and where an episode ran, not on what it
# did.
VOLATILE = {"started_unix", "finished_unix", "worker", "wall_seconds",
            "episode_wall_seconds", "run_dir", "record_html"}


def fake_episode(*, task_name, method, seed, severity, run_dir, record=None,
                 headless=True, max_sim_seconds=900.0, progress=False,
                 sleep=0.05):
    """A deterministic stand-in for run_episode (the key decides all)."""
    time.sleep(sleep)
    generator = random.Random(f"{task_name}/{method}/{severity}/{seed}")
    layers = generator.choice([0, 2, 3, 4])
    if record:
        Path(record).write_text("<html>fake replay</html>")
    Path(run_dir, "summary.json").write_text("{}")
    return {"task": task_name, "method": method, "seed": seed,
            "severity": severity, "success": layers == 4,
            "progress": layers / 4, "layers": layers,
            "steps": generator.randint(1, 6),
            "recoveries": generator.randint(0, 2), "wall_seconds": sleep,
            "run_dir": run_dir}


def raising_episode(**kwargs):
    """Raises for seed 1, else as fake_episode."""
    if kwargs["seed"] == 1:
        raise RuntimeError("grounding exploded")
    return fake_episode(**kwargs)


def exiting_episode(**kwargs):
    """Kills its worker process for seed 1, else as fake_episode."""
    if kwargs["seed"] == 1:
        os._exit(17)
    return fake_episode(**kwargs)


def slow_episode(**kwargs):
    """fake_episode, slow enough to be killed in the middle of a run."""
    return fake_episode(**kwargs, sleep=0.4)


def hanging_episode(**kwargs):
    """Writes its worker's pid beside its run directory, then runs for a
    minute (long enough to be interrupted)."""
    Path(kwargs["run_dir"]).parent.joinpath(
        f"pid_{kwargs['seed']}").write_text(str(os.getpid()))
    return fake_episode(**kwargs, sleep=60.0)


def stable(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in VOLATILE}


def read_lines(path: Path) -> list:
    """Every line of episodes.jsonl, parsed (fails on a bad line)."""
    text = path.read_text()
    assert text.endswith("\n"), "the file must end with a whole line"
    return [json.loads(line) for line in text.splitlines()]


def run_cli(arguments, **kwargs):
    """`novaplan bench tasks` in a subprocess that can import this file."""
    environment = dict(os.environ)
    environment["PYTHONPATH"] = os.pathsep.join(
        [str(TESTS_DIR), str(REPOSITORY),
         environment.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, "-m", "novaplan_drake.cli", "bench", "tasks",
         "--task", "stacking", "--no-progress", "--json", *arguments],
        cwd=REPOSITORY, env=environment, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, **kwargs)


class TestGrid(unittest.TestCase):
    def test_every_method_gets_the_same_seeds(self):
        """Trial i has seed offset + i for every task, method, severity."""
        grid = episode_grid(tasks=["stacking"],
                            methods=["novaplan", "novaflow"],
                            severities=["clean", "hard"], trials=3,
                            seed_offset=100)
        self.assertEqual(len(grid), 12)
        self.assertEqual(len(set(grid)), 12)
        for method in ("novaplan", "novaflow"):
            for severity in ("clean", "hard"):
                self.assertEqual(
                    [k.seed for k in grid
                     if k.method == method and k.severity == severity],
                    [100, 101, 102])
        # Methods vary fastest: a run cut short stays paired.
        self.assertEqual([k.method for k in grid[:2]],
                         ["novaplan", "novaflow"])

    def test_methods_are_the_episode_methods(self):
        """The runner's copy of METHODS is episode.METHODS."""
        try:
            from novaplan_drake.episode import METHODS as episode_methods
        except ImportError as error:
            self.skipTest(f"the episode diagram does not import: {error}")
        self.assertEqual(METHODS, episode_methods)

    def test_bad_arguments_are_refused(self):
        """Unknown severities and methods fail before anything runs."""
        with tempfile.TemporaryDirectory() as out:
            with self.assertRaises(BenchError):
                run_benchmark(out=out, tasks=["stacking"],
                              methods=["novaplan"], severities=["awful"],
                              trials=1)
            with self.assertRaises(BenchError):
                run_benchmark(out=out, tasks=["stacking"],
                              methods=["novaplan-magic"], trials=1)
            self.assertFalse(Path(out, EPISODES_FILE).exists())


class TestEpisodeLog(unittest.TestCase):
    def test_torn_last_line_is_cut_and_kept_aside(self):
        """A torn tail is cut before appending (and kept in .torn)."""
        with tempfile.TemporaryDirectory() as out:
            path = Path(out, EPISODES_FILE)
            whole = {"task": "t", "method": "m", "severity": "default",
                     "seed": 0, "success": True}
            path.write_text(json.dumps(whole) + "\n" + '{"task": "t", "me')
            self.assertEqual(len(read_episode_records(path).records), 1)
            self.assertEqual(read_episode_records(path).bad_lines, 1)
            with EpisodeLog(path) as log:
                log.append(dict(whole, seed=1))
            self.assertEqual([r["seed"] for r in read_lines(path)], [0, 1])
            self.assertEqual(Path(out, TORN_FILE).read_text(),
                             '{"task": "t", "me\n')

    def test_one_runner_per_folder(self):
        """A second runner on a folder that is being written is refused."""
        with tempfile.TemporaryDirectory() as out:
            with open(Path(out, ".bench.lock"), "w") as held:
                fcntl.flock(held, fcntl.LOCK_EX)
                with self.assertRaises(BenchError):
                    run_benchmark(out=out, tasks=["stacking"],
                                  methods=["novaplan"], trials=1,
                                  episode_function=fake_episode,
                                  show_progress=False)


class TestRunner(unittest.TestCase):
    def test_process_pool_and_ray_give_the_same_episodes(self):
        """2 episodes, process pool vs local Ray cluster: same results."""
        try:
            import ray  # noqa: F401
        except ImportError:
            self.skipTest("ray is not installed")
        arguments = dict(tasks=["stacking"], methods=["novaplan", "novaflow"],
                         severities=["default"], trials=1, workers=2,
                         record=True, show_progress=False,
                         episode_function=fake_episode)
        records = {}
        with tempfile.TemporaryDirectory() as root:
            for executor in ("process", "ray"):
                out = Path(root, executor)
                summary = run_benchmark(out=out, executor=executor,
                                        address="local", **arguments)
                self.assertTrue(summary["complete"])
                self.assertEqual(summary["episodes_run"], 2)
                lines = read_lines(out / EPISODES_FILE)
                self.assertEqual(len(lines), 2)
                for line in lines:
                    run_dir = out / "runs" / EpisodeKey.from_record(
                        line).name
                    self.assertEqual(Path(line["run_dir"]), run_dir)
                    self.assertTrue((run_dir / "summary.json").exists())
                    self.assertTrue((run_dir / "replay.html").exists())
                    self.assertIsNone(line["error"])
                meta = json.loads((out / META_FILE).read_text())
                self.assertEqual(meta["executor"], executor)
                self.assertEqual(meta["workers"], 2)
                self.assertEqual(meta["episodes_run"], 2)
                self.assertTrue(meta["sessions"][0]["finished"])
                # Which code ran them (this checkout: a commit).
                code = meta["sessions"][0]["code"]
                self.assertEqual(code["package_version"],
                                 novaplan_drake.__version__)
                if (Path(novaplan_drake.__file__).parents[1]
                        / ".git").exists():
                    self.assertRegex(code["commit"], r"^[0-9a-f]{40}$")
                records[executor] = sorted(
                    (stable(r) for r in lines),
                    key=lambda r: (r["method"], r["seed"]))
        self.assertEqual(records["process"], records["ray"])

    def test_episode_that_raises_is_recorded_as_failed(self):
        """An exception is a failed episode with its error, not a crash."""
        with tempfile.TemporaryDirectory() as out:
            summary = run_benchmark(out=out, tasks=["stacking"],
                                    methods=["novaplan"], trials=2,
                                    workers=1, show_progress=False,
                                    episode_function=raising_episode)
            self.assertTrue(summary["complete"])
            by_seed = {r["seed"]: r
                       for r in read_lines(Path(out, EPISODES_FILE))}
            self.assertIsNone(by_seed[0]["error"])
            failed = by_seed[1]
            self.assertFalse(failed["success"])
            self.assertEqual(failed["progress"], 0.0)
            self.assertEqual(failed["error"],
                             "RuntimeError: grounding exploded")
            self.assertIn("grounding exploded", Path(
                failed["run_dir"], "error.txt").read_text())
            # After the fix, --retry-raised runs just that one again.
            summary = run_benchmark(out=out, tasks=["stacking"],
                                    methods=["novaplan"], trials=2,
                                    workers=1, show_progress=False,
                                    retry_raised=True,
                                    episode_function=fake_episode)
            self.assertEqual(summary["episodes_run"], 1)
            self.assertEqual(len(read_lines(Path(out, EPISODES_FILE))), 3)
            records = read_episode_records(Path(out, EPISODES_FILE))
            self.assertEqual(records.superseded, 1)
            retried = {r["seed"]: r for r in records.records}[1]
            self.assertIsNone(retried["error"])
            self.assertFalse(Path(retried["run_dir"], "error.txt").exists())

    def test_resume_after_a_killed_worker_and_a_torn_line(self):
        """A dead worker loses only its episode; the rerun runs just it."""
        with tempfile.TemporaryDirectory() as out:
            first = run_cli(["--method", "novaplan", "--trials", "3",
                             "--workers", "1", "--out", out,
                             "--episode-function",
                             "test_bench_runner:exiting_episode"])
            stdout, stderr = first.communicate(timeout=60)
            self.assertEqual(first.returncode, 1, stderr)
            self.assertEqual(json.loads(stdout.splitlines()[-1])["lost"],
                             ["stacking_novaplan_default_1"])
            path = Path(out, EPISODES_FILE)
            before = {r["seed"]: r for r in read_lines(path)}
            self.assertEqual(sorted(before), [0, 2])
            # As if a writer had died mid-line.
            with open(path, "a") as f:
                f.write('{"task": "stacking", "method": "novap')
            summary = run_benchmark(out=out, tasks=["stacking"],
                                    methods=["novaplan"], trials=3,
                                    workers=1, show_progress=False,
                                    episode_function=fake_episode)
            self.assertEqual(summary["already_recorded"], 2)
            self.assertEqual(summary["episodes_run"], 1)
            after = read_lines(path)
            self.assertEqual([r["seed"] for r in after], [0, 2, 1])
            # The episodes recorded before were not run again.
            for record in after[:2]:
                self.assertEqual(record, before[record["seed"]])
            meta = json.loads(Path(out, META_FILE).read_text())
            self.assertEqual([s["episodes_run"] for s in meta["sessions"]],
                             [2, 1])
            self.assertEqual(meta["sessions"][0]["episodes_lost"], 1)

    def test_resume_after_the_runner_is_killed(self):
        """SIGKILL of the runner mid-run: the rerun completes the grid."""
        with tempfile.TemporaryDirectory() as out:
            path = Path(out, EPISODES_FILE)
            runner = run_cli(["--method", "novaplan,novaflow", "--trials",
                              "3", "--workers", "1", "--out", out,
                              "--episode-function",
                              "test_bench_runner:slow_episode"],
                             start_new_session=True)
            try:
                deadline = time.monotonic() + 45
                while (not path.exists() or len(
                        path.read_bytes().splitlines()) < 2):
                    if runner.poll() is not None:
                        self.fail(f"the runner ended before it was killed: "
                                  f"{runner.communicate()}")
                    self.assertLess(time.monotonic(), deadline)
                    time.sleep(0.05)
            finally:
                # The runner and its worker: its own new process group.
                os.killpg(runner.pid, signal.SIGKILL)
                runner.communicate()
            recorded = len(read_lines(path))
            self.assertLess(recorded, 6)
            summary = run_benchmark(out=out, tasks=["stacking"],
                                    methods=["novaplan", "novaflow"],
                                    trials=3, workers=2,
                                    show_progress=False,
                                    episode_function=fake_episode)
            self.assertEqual(summary["already_recorded"], recorded)
            self.assertEqual(summary["episodes_run"], 6 - recorded)
            keys = [EpisodeKey.from_record(r) for r in read_lines(path)]
            self.assertEqual(len(keys), 6)
            self.assertEqual(len(set(keys)), 6)

    def test_sigterm_stops_the_workers(self):
        """SIGTERM of the runner alone: it exits 143 and its worker does not
        run on orphaned."""
        with tempfile.TemporaryDirectory() as out:
            runner = run_cli(["--method", "novaplan", "--trials", "1",
                              "--workers", "1", "--out", out,
                              "--episode-function",
                              "test_bench_runner:hanging_episode"],
                             start_new_session=True)
            try:
                pid_file = Path(out, "runs", "pid_0")
                deadline = time.monotonic() + 45
                while not pid_file.exists() or not pid_file.read_text():
                    if runner.poll() is not None:
                        self.fail(f"the runner ended early: "
                                  f"{runner.communicate()}")
                    self.assertLess(time.monotonic(), deadline)
                    time.sleep(0.05)
                worker = int(pid_file.read_text())
                runner.send_signal(signal.SIGTERM)
                _, stderr = runner.communicate(timeout=30)
                self.assertEqual(runner.returncode, 143, stderr)
                self.assertIn("interrupted", stderr)
                deadline = time.monotonic() + 10
                while _alive(worker):
                    self.assertLess(time.monotonic(), deadline,
                                    "the worker outlived the runner")
                    time.sleep(0.1)
            finally:
                if runner.poll() is None:
                    os.killpg(runner.pid, signal.SIGKILL)
                    runner.communicate()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


if __name__ == "__main__":
    unittest.main()
