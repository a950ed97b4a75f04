"""`novaplan bench tasks`: the task benchmark's episode grid, in parallel.

The grid is task x method x severity x trial; trial i runs with seed
seed_offset + i for every method, so all methods start from the same
initial scenes. Episodes run in worker processes on this machine (a spawn
process pool, the default) or as Ray tasks on a Ray cluster; the runner
itself only submits, collects and writes:

    DIR/
      episodes.jsonl     one JSON line per finished episode, append only
      run_meta.json      the sessions that wrote it: executor, workers,
                         start and end times (the report's throughput)
      runs/<task>_<method>_<severity>_<seed>/
        ...              the episode's run directory (run.json, steps)
        replay.html      its Meshcat replay, with --record
        error.txt        the traceback, when the episode raised

Crash safety: each finished episode is appended by the parent process as
one os.write of the whole line to a file opened with O_APPEND, then
fsynced, so a crash or a kill of the runner (or of a worker) loses at most
the episodes in flight. A rerun with the same DIR resumes: it skips the
episodes whose key (task, method, severity, seed) is already recorded, and
cuts off a torn last line (kept aside in episodes.jsonl.torn) before it
appends. An episode that raises is recorded as a failed episode with the
error text (a rerun with --retry-raised runs those again, and its line
supersedes the first); an episode whose worker process dies is *not*
recorded (it is "lost"), so the next rerun runs it again.
"""

import argparse
import collections
import dataclasses as dc
import datetime
import fcntl
import importlib
import json
import logging
import multiprocessing
import os
import pickle
import platform
import shutil
import socket
import sys
import threading
import time
import traceback
from pathlib import Path

LOGGER = logging.getLogger(__name__)

# The methods in the order reports list them. The same names as
# novaplan_drake.episode.METHODS (tests/test_bench_runner.py checks); a copy
# so that the runner and the report work without importing the diagram.
METHODS = ("novaplan", "novaflow", "novaplan-no-hand-flow",
           "novaplan-no-recovery", "novaplan-greedy")
SEVERITIES = ("clean", "default", "hard")
DEFAULT_EPISODE_FUNCTION = "novaplan_drake.episode:run_episode"
EXECUTORS = ("process", "ray")

EPISODES_FILE = "episodes.jsonl"
TORN_FILE = "episodes.jsonl.torn"
META_FILE = "run_meta.json"
LOCK_FILE = ".bench.lock"
RUNS_FOLDER = "runs"
REPLAY_FILE = "replay.html"


class BenchError(ValueError):
    """A benchmark that cannot run as asked (bad arguments, busy DIR)."""


@dc.dataclass(frozen=True, order=True)
class EpisodeKey:
    """What identifies an episode in the grid (and in episodes.jsonl)."""

    task: str
    method: str
    severity: str
    seed: int

    @property
    def name(self) -> str:
        """The episode's run directory name."""
        return f"{self.task}_{self.method}_{self.severity}_{self.seed}"

    def as_dict(self) -> dict:
        return dc.asdict(self)

    @staticmethod
    def from_record(record) -> "EpisodeKey | None":
        """The key of a recorded episode, or None if it has none."""
        try:
            return EpisodeKey(task=str(record["task"]),
                              method=str(record["method"]),
                              severity=str(record["severity"]),
                              seed=int(record["seed"]))
        except (KeyError, TypeError, ValueError):
            return None


def episode_grid(*, tasks, methods, severities, trials: int,
                 seed_offset: int = 0) -> list:
    """The EpisodeKeys of the grid, methods innermost.

    Methods vary fastest so that a run cut short still holds every method
    on the same seeds (a fair partial comparison).
    """
    return [EpisodeKey(task, method, severity, seed_offset + trial)
            for task in tasks
            for severity in severities
            for trial in range(trials)
            for method in methods]


# ---------------------------------------------------------------------------
# episodes.jsonl


@dc.dataclass
class EpisodeRecords:
    """What episodes.jsonl holds: the records, first one per key."""

    records: list
    bad_lines: int = 0  # torn or not JSON or without a key
    duplicates: int = 0  # lines whose key an earlier line already had
    superseded: int = 0  # raised episodes that a --retry-raised rerun ran

    def keys(self) -> set:
        return {EpisodeKey.from_record(record) for record in self.records}


def read_episode_records(path) -> EpisodeRecords:
    """Reads episodes.jsonl, skipping (and counting) lines it can't use.

    A torn last line (a kill mid-write on a filesystem that tears) and any
    other unusable line are skipped. Of two lines with the same key the
    first wins (the runner never records a key twice on its own), unless
    the first raised: then a later one is a --retry-raised rerun's.
    """
    result = EpisodeRecords(records=[])
    path = Path(path)
    if not path.exists():
        return result
    position = {}
    for line in path.read_bytes().split(b"\n"):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            result.bad_lines += 1
            continue
        key = EpisodeKey.from_record(record) if isinstance(
            record, dict) else None
        if key is None:
            result.bad_lines += 1
        elif key not in position:
            position[key] = len(result.records)
            result.records.append(record)
        elif result.records[position[key]].get("error") is not None:
            result.records[position[key]] = record
            result.superseded += 1
        else:
            result.duplicates += 1
    return result


def _jsonable(value):
    """json.dumps' fallback for what episode results may hold."""
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        try:
            return value.item()
        except (TypeError, ValueError):
            pass
    if hasattr(value, "tolist"):  # numpy arrays
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    return repr(value)


def encode_record(record: dict) -> bytes:
    """One episodes.jsonl line, newline included."""
    return (json.dumps(record, sort_keys=True, default=_jsonable)
            + "\n").encode()


class EpisodeLog:
    """The append-only episodes.jsonl, written by the parent process only.

    Each append is a single os.write of the whole line with O_APPEND (so
    lines never interleave or land mid-line), then an fsync (so a line
    that was reported written survives a crash of the machine).
    """

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._cut_torn_tail()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT,
                           0o644)

    def _cut_torn_tail(self):
        # A line without its newline was cut short by a crash mid-write;
        # appending after it would glue the next record onto it. Keep the
        # fragment aside (nothing is thrown away) and cut it off.
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        data = self.path.read_bytes()
        if data.endswith(b"\n"):
            return
        keep = data.rfind(b"\n") + 1
        fragment = data[keep:]
        LOGGER.warning("%s: cutting off a torn last line of %d bytes "
                       "(kept in %s)", self.path, len(fragment), TORN_FILE)
        with open(self.path.with_name(TORN_FILE), "ab") as torn:
            torn.write(fragment + b"\n")
            torn.flush()
            os.fsync(torn.fileno())
        os.truncate(self.path, keep)

    def append(self, record: dict):
        data = encode_record(record)
        written = os.write(self._fd, data)
        if written != len(data):
            # Only a full disk does this; the next rerun cuts the torn
            # line off again.
            raise OSError(f"{self.path}: wrote {written} of {len(data)} "
                          f"bytes")
        os.fsync(self._fd)

    def close(self):
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


def _atomic_write_json(path: Path, value):
    temporary = path.with_name(f".{path.name}.tmp")
    with open(temporary, "w") as f:
        json.dump(value, f, indent=2, sort_keys=True, default=_jsonable)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def read_run_meta(out) -> dict:
    """DIR/run_meta.json, or an empty one."""
    path = Path(out) / META_FILE
    if not path.exists():
        return {"sessions": []}
    try:
        return json.loads(path.read_text())
    except ValueError:
        LOGGER.warning("%s is not JSON; starting a new one", path)
        return {"sessions": []}


def summarise_sessions(sessions: list) -> dict:
    """Throughput over the sessions that ran: episodes / their wall span."""
    episodes = sum(s.get("episodes_run", 0) for s in sessions)
    wall = sum(max(s.get("ended_unix", s["started_unix"])
                   - s["started_unix"], 0.0) for s in sessions)
    return {
        "episodes_run": episodes,
        "wall_seconds": wall,
        "episodes_per_hour": 3600.0 * episodes / wall if wall > 0 else None,
        "started_unix": min((s["started_unix"] for s in sessions),
                            default=None),
        "ended_unix": max((s.get("ended_unix", s["started_unix"])
                           for s in sessions), default=None),
    }


class _RunMeta:
    """The runner's session in DIR/run_meta.json, rewritten atomically."""

    def __init__(self, out: Path, session: dict):
        self.path = out / META_FILE
        self.meta = read_run_meta(out)
        self.meta.setdefault("sessions", [])
        self.session = session
        self.meta["sessions"].append(session)
        self.write()

    def write(self):
        # The session's end moves on with every episode, so a killed run
        # still has its span up to its last recorded episode.
        self.session["ended_unix"] = time.time()
        self.session["ended_at"] = _iso(self.session["ended_unix"])
        self.meta.update(summarise_sessions(self.meta["sessions"]))
        latest = self.meta["sessions"][-1]
        self.meta["executor"] = latest["executor"]
        self.meta["workers"] = latest["workers"]
        _atomic_write_json(self.path, self.meta)


def code_version() -> dict:
    """Which code runs the episodes: the package's version and, from a git
    checkout, its commit and whether it has uncommitted changes (a
    benchmark folder filled over several sessions says which ran what)."""
    import subprocess
    import novaplan_drake
    package = Path(novaplan_drake.__file__).resolve().parent
    version = {"package_version": getattr(novaplan_drake, "__version__",
                                          None),
               "package_path": str(package), "commit": None, "dirty": None}
    try:
        commit = subprocess.run(
            ["git", "-C", str(package.parent), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True)
        status = subprocess.run(
            ["git", "-C", str(package.parent), "status", "--porcelain",
             "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return version  # an installed wheel: no checkout to ask
    version["commit"] = commit.stdout.strip() or None
    version["dirty"] = bool(status.stdout.strip())
    return version


def _iso(unix_seconds: float) -> str:
    return datetime.datetime.fromtimestamp(
        unix_seconds, datetime.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------
# One episode, in a worker process


def function_reference(function) -> str:
    """'module:function' of a module-level function."""
    return f"{function.__module__}:{function.__qualname__}"


_RESOLVED = {}


def resolve_episode_function(reference):
    """The callable of a 'module:function' reference (or the callable)."""
    if callable(reference):
        return reference
    if reference not in _RESOLVED:
        module_name, separator, attribute = str(reference).partition(":")
        if not separator or not module_name or not attribute:
            raise BenchError(f"episode function {reference!r} is not "
                             f"'module:function'")
        value = importlib.import_module(module_name)
        for part in attribute.split("."):
            value = getattr(value, part)
        if not callable(value):
            raise BenchError(f"episode function {reference!r} is not "
                             f"callable")
        _RESOLVED[reference] = value
    return _RESOLVED[reference]


def run_one_episode(episode_function, key: EpisodeKey, run_dir: str,
                    record_html, max_sim_seconds: float) -> dict:
    """Runs one episode in a worker; returns its record, never raises.

    The record is the episode's own result with the key's fields imposed
    (the runner's bookkeeping must not depend on what an episode echoes
    back), the runner's timing, and `error` (None, or the exception text
    of an episode that raised; it then counts as a failed episode).
    """
    started = time.time()
    wall_start = time.perf_counter()
    run_dir = Path(run_dir)
    # A run directory without a record is left over from an episode lost
    # in flight; its files must not mix with this run's.
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    error = None
    try:
        function = resolve_episode_function(episode_function)
        result = function(task_name=key.task, method=key.method,
                          seed=key.seed, severity=key.severity,
                          run_dir=str(run_dir), record=record_html,
                          headless=True, max_sim_seconds=max_sim_seconds,
                          progress=False)
        if not isinstance(result, dict):
            raise TypeError(f"the episode function returned "
                            f"{type(result).__name__}, not a dict")
        # Round trip through JSON here, so what comes back to the parent
        # (pickled) is exactly what it will write.
        result = json.loads(json.dumps(result, default=_jsonable))
    except (Exception, SystemExit) as exception:
        error = f"{type(exception).__name__}: {exception}"
        details = traceback.format_exc()
        (run_dir / "error.txt").write_text(details)
        result = {"success": False, "progress": 0.0, "steps": 0,
                  "recoveries": 0, "traceback": details}
    total_wall = time.perf_counter() - wall_start
    reported_severity = result.get("severity")
    record = dict(result)
    record.update(key.as_dict())
    if reported_severity not in (None, key.severity):
        record["reported_severity"] = reported_severity
    record["success"] = bool(record.get("success", False))
    record.setdefault("progress", 1.0 if record["success"] else 0.0)
    record.setdefault("wall_seconds", total_wall)
    record.update({
        "error": error,
        "run_dir": str(run_dir),
        "record_html": str(record_html) if record_html else None,
        "episode_wall_seconds": total_wall,
        "started_unix": started,
        "finished_unix": time.time(),
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    })
    return record


# ---------------------------------------------------------------------------
# Executors: each yields (key, record) for a finished episode and
# (key, None) for one lost with its worker.


def _process_pool_outcomes(work, call_arguments, workers: int,
                           fresh_process_per_episode: bool):
    import concurrent.futures as futures
    from concurrent.futures.process import BrokenProcessPool

    # Spawn, not fork: Drake, renderers and threads don't survive a fork.
    # One process per episode by default, so that no episode's result can
    # depend on what ran before it in the same process.
    context = multiprocessing.get_context("spawn")

    def make_pool():
        return futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=context,
            max_tasks_per_child=1 if fresh_process_per_episode else None)

    pending = collections.deque(work)
    in_flight = {}
    pool = make_pool()
    try:
        while pending or in_flight:
            # At most `workers` submitted at once: what is submitted is in
            # flight, which bounds what a kill of the runner can lose.
            while pending and len(in_flight) < workers:
                key = pending.popleft()
                in_flight[pool.submit(run_one_episode,
                                      *call_arguments(key))] = key
            done, _ = futures.wait(in_flight,
                                   return_when=futures.FIRST_COMPLETED)
            broken = False
            for future in done:
                key = in_flight.pop(future)
                try:
                    yield key, future.result()
                except BrokenProcessPool:
                    broken = True
                    yield key, None
            if broken:
                # A dead worker takes the whole pool down: everything else
                # in flight is lost with it. Start a new pool for the rest.
                for future in futures.as_completed(list(in_flight)):
                    key = in_flight.pop(future)
                    try:
                        yield key, future.result()
                    except BrokenProcessPool:
                        yield key, None
                pool.shutdown(wait=True)
                pool = make_pool()
    except BaseException:
        # Interrupted (Ctrl-C, a SIGTERM the command turned into an exit,
        # or the consumer stopped): the episodes in flight are lost either
        # way, so their workers are stopped rather than waited for (they
        # would run on, orphaned, after a kill of the runner).
        _terminate_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _terminate_workers(pool) -> None:
    """Terminates a ProcessPoolExecutor's worker processes.

    The executor has no public way before Python 3.14's
    terminate_workers; its workers are this process's multiprocessing
    children (the runner starts no others), which
    `multiprocessing.active_children` lists.
    """
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:  # Python 3.14+
        terminate()
        return
    children = multiprocessing.active_children()
    for process in children:
        process.terminate()
    for process in children:
        process.join(timeout=5)


def _code_paths() -> list:
    """The driver's import paths outside the Python installation.

    The workers of a local Ray cluster get them (as a spawned process
    pool's workers get sys.path), so both import the same code.
    """
    prefixes = {os.path.realpath(p) for p in (sys.prefix, sys.base_prefix,
                                              sys.exec_prefix)}
    paths = []
    for entry in sys.path:
        real = os.path.realpath(entry or os.curdir)
        if os.path.isdir(real) and not any(
                real == p or real.startswith(p + os.sep) for p in prefixes):
            if real not in paths:
                paths.append(real)
    return paths


def _ray_outcomes(work, call_arguments, workers: int, address,
                  fresh_process_per_episode: bool):
    try:
        import ray
    except ImportError as error:
        raise BenchError("--executor ray needs Ray: pip install "
                         "ray==2.61.0") from error

    started_here = False
    if not ray.is_initialized():
        if address in (None, "", "local"):
            # A new local cluster of `workers` CPUs on this machine ('local'
            # also keeps a RAY_ADDRESS in the environment from applying).
            ray.init(address="local", num_cpus=workers,
                     include_dashboard=False,
                     logging_level=logging.WARNING,
                     runtime_env={"env_vars": {
                         "PYTHONPATH": os.pathsep.join(_code_paths())}})
        else:
            # An existing cluster: its nodes need novaplan_drake (and the
            # episode function's module) installed.
            ray.init(address=address, logging_level=logging.WARNING)
        started_here = True
    # No retries: a worker that dies loses its episode, as in the process
    # pool, and the rerun runs it (exceptions are caught inside anyway).
    remote_episode = ray.remote(
        num_cpus=1, max_retries=0, retry_exceptions=False,
        max_calls=1 if fresh_process_per_episode else 0)(run_one_episode)
    pending = collections.deque(work)
    in_flight = {}
    try:
        while pending or in_flight:
            while pending and len(in_flight) < workers:
                key = pending.popleft()
                in_flight[remote_episode.remote(*call_arguments(key))] = key
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for reference in done:
                key = in_flight.pop(reference)
                try:
                    yield key, ray.get(reference)
                except ray.exceptions.RayError as error:
                    LOGGER.warning("%s lost: %s", key.name,
                                   str(error).splitlines()[0])
                    yield key, None
    finally:
        for reference in in_flight:
            ray.cancel(reference, force=True)
        if started_here:
            ray.shutdown()


# ---------------------------------------------------------------------------
# Progress


class ProgressBar:
    """Episodes done/total, success so far and ETA, on stderr.

    Rewrites one line on a terminal; prints a line per episode otherwise
    (logs, CI), which is what a reader of a log wants anyway.
    """

    def __init__(self, total: int, already_recorded: int, stream=None,
                 enabled: bool = True):
        self.total = total
        self.already = already_recorded
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.done = 0
        self.successes = 0
        self.errors = 0
        self.lost = 0
        self.start = time.perf_counter()
        self.on_terminal = hasattr(self.stream, "isatty") and \
            self.stream.isatty()
        self._show(None)

    def update(self, key: EpisodeKey, record):
        if record is None:
            self.lost += 1
        else:
            self.done += 1
            self.successes += int(record["success"])
            self.errors += int(record.get("error") is not None)
        self._show(key)

    def _show(self, key):
        if not self.enabled:
            return
        finished = self.done + self.lost
        remaining = self.total - self.already - finished
        elapsed = time.perf_counter() - self.start
        eta = (_duration(elapsed / finished * remaining) if finished
               else "?")
        rate = (f"{100.0 * self.successes / self.done:.0f}%" if self.done
                else "-")
        line = (f"bench: {self.already + self.done}/{self.total} episodes"
                f" (+{self.already} recorded before), success "
                f"{self.successes}/{self.done} ({rate})")
        if self.errors:
            line += f", {self.errors} raised"
        if self.lost:
            line += f", {self.lost} lost"
        line += f", elapsed {_duration(elapsed)}, ETA {eta}"
        if key is not None and not self.on_terminal:
            line += f"  [{key.name}]"
        if self.on_terminal:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self):
        if self.enabled and self.on_terminal:
            self.stream.write("\n")
            self.stream.flush()


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


# ---------------------------------------------------------------------------
# The runner


def known_task_names() -> list:
    from novaplan_drake.tasks import task_names
    return list(task_names())


def _check_names(kind: str, names, known):
    unknown = [name for name in names if name not in known]
    if unknown:
        raise BenchError(f"unknown {kind} {', '.join(unknown)}; "
                         f"known: {', '.join(known)}")


def run_benchmark(*, out, tasks, methods, severities=("default",),
                  trials: int = 10, workers: int = 1,
                  executor: str = "process", address=None,
                  seed_offset: int = 0, record: bool = False,
                  max_sim_seconds: float = 900.0,
                  episode_function=DEFAULT_EPISODE_FUNCTION,
                  fresh_process_per_episode: bool = True,
                  retry_raised: bool = False,
                  show_progress: bool = True) -> dict:
    """Runs (or resumes) the grid into `out`; returns a summary.

    `episode_function` is a 'module:function' reference (or a module-level
    function) with run_episode's keyword arguments that returns its result
    dict; the tests give it a fast fake. Names are checked against the
    task registry and METHODS only for the real episode function.
    """
    if executor not in EXECUTORS:
        raise BenchError(f"unknown executor {executor!r}; executors: "
                         f"{', '.join(EXECUTORS)}")
    if trials < 0 or workers < 1:
        raise BenchError("--trials must be >= 0 and --workers >= 1")
    _check_names("severity", severities, SEVERITIES)
    if episode_function == DEFAULT_EPISODE_FUNCTION:
        _check_names("task", tasks, known_task_names())
        _check_names("method", methods, METHODS)
    if not isinstance(episode_function, str):
        # It travels to the workers by reference; fail now, not per
        # episode, if it can't.
        try:
            pickle.dumps(episode_function)
        except (pickle.PicklingError, AttributeError, TypeError) as error:
            raise BenchError(f"the episode function must be a module-level "
                             f"function: {error}") from error
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)

    # One runner per DIR at a time: two would record the same episodes.
    lock = open(out / LOCK_FILE, "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as error:
        lock.close()
        raise BenchError(f"another bench run is writing {out}") from error
    try:
        return _run_locked(
            out=out, tasks=tasks, methods=methods, severities=severities,
            trials=trials, workers=workers, executor=executor,
            address=address, seed_offset=seed_offset, record=record,
            max_sim_seconds=max_sim_seconds,
            episode_function=episode_function,
            fresh_process_per_episode=fresh_process_per_episode,
            retry_raised=retry_raised, show_progress=show_progress)
    finally:
        lock.close()


def _run_locked(*, out: Path, tasks, methods, severities, trials, workers,
                executor, address, seed_offset, record, max_sim_seconds,
                episode_function, fresh_process_per_episode,
                retry_raised, show_progress) -> dict:
    grid = episode_grid(tasks=tasks, methods=methods, severities=severities,
                        trials=trials, seed_offset=seed_offset)
    log = EpisodeLog(out / EPISODES_FILE)
    recorded = {EpisodeKey.from_record(record)
                for record in read_episode_records(log.path).records
                if not (retry_raised and record.get("error") is not None)}
    work = [key for key in grid if key not in recorded]
    already = len(grid) - len(work)
    reference = (episode_function if isinstance(episode_function, str)
                 else function_reference(episode_function))

    def call_arguments(key):
        run_dir = out / RUNS_FOLDER / key.name
        record_html = str(run_dir / REPLAY_FILE) if record else None
        return (episode_function, key, str(run_dir), record_html,
                max_sim_seconds)

    session = {
        "started_unix": time.time(),
        "executor": executor,
        "address": address if executor == "ray" else None,
        "workers": workers,
        "episode_function": reference,
        "fresh_process_per_episode": fresh_process_per_episode,
        "retry_raised": retry_raised,
        "grid": {"tasks": list(tasks), "methods": list(methods),
                 "severities": list(severities),
                 "seeds": [seed_offset + i for i in range(trials)]},
        "planned": len(grid),
        "already_recorded": already,
        "episodes_run": 0,
        "episodes_lost": 0,
        "host": socket.gethostname(),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
        "python": platform.python_version(),
        "code": code_version(),
        "finished": False,
    }
    session["started_at"] = _iso(session["started_unix"])
    meta = _RunMeta(out, session)
    progress = ProgressBar(len(grid), already, enabled=show_progress)
    lost = []
    successes = 0
    if executor == "process":
        outcomes = _process_pool_outcomes(work, call_arguments, workers,
                                          fresh_process_per_episode)
    else:
        outcomes = _ray_outcomes(work, call_arguments, workers, address,
                                 fresh_process_per_episode)
    try:
        for key, episode_record in outcomes:
            if episode_record is None:
                lost.append(key)
                session["episodes_lost"] += 1
            else:
                log.append(episode_record)
                session["episodes_run"] += 1
                successes += int(episode_record["success"])
            progress.update(key, episode_record)
            meta.write()
        session["finished"] = True
    finally:
        outcomes.close()
        progress.close()
        log.close()
        meta.write()
    if lost:
        LOGGER.warning("%d episodes lost with their worker processes (%s); "
                       "rerun with the same --out to run them", len(lost),
                       ", ".join(key.name for key in lost))
    return {
        "out": str(out),
        "planned": len(grid),
        "already_recorded": already,
        "episodes_run": session["episodes_run"],
        "successes": successes,
        "lost": [key.name for key in lost],
        "complete": not lost,
        "wall_seconds": session["ended_unix"] - session["started_unix"],
        "executor": executor,
        "workers": workers,
    }


# ---------------------------------------------------------------------------
# Command line


def _list_argument(text: str, everything) -> list:
    """'a,b' -> ['a', 'b']; 'all' -> everything (a list or a callable)."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    if names == ["all"]:
        return list(everything() if callable(everything) else everything)
    return names


def add_bench_tasks_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--task", default="all",
                        help="task name(s), comma separated, or 'all' "
                             "(default)")
    parser.add_argument("--method", default="novaplan",
                        help="method(s), comma separated, or 'all': "
                             + ", ".join(METHODS))
    parser.add_argument("--trials", type=int, default=10,
                        help="trials per task, method and severity; trial "
                             "i has seed seed-offset + i (default 10)")
    parser.add_argument("--severity", default="default",
                        help="artifact severity(ies), comma separated, or "
                             "'all': clean, default, hard")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="episodes at once (default: the CPUs, "
                             f"{os.cpu_count()})")
    parser.add_argument("--out", required=True,
                        help="the benchmark folder; rerunning with the same "
                             "one resumes")
    parser.add_argument("--executor", choices=EXECUTORS, default="process",
                        help="process: a process pool on this machine "
                             "(default); ray: Ray tasks")
    parser.add_argument("--address",
                        help="with --executor ray: the cluster's address "
                             "(default 'local': start one with --workers "
                             "CPUs)")
    parser.add_argument("--seed-offset", type=int, default=0)
    parser.add_argument("--record", action="store_true",
                        help="save each episode's Meshcat replay in its "
                             "run directory")
    parser.add_argument("--max-sim-seconds", type=float, default=900.0,
                        help="simulated-time budget of an episode")
    parser.add_argument("--episode-function",
                        default=DEFAULT_EPISODE_FUNCTION,
                        metavar="MODULE:FUNCTION",
                        help="what runs one episode (run_episode's keyword "
                             "arguments, returns its result dict)")
    parser.add_argument("--reuse-worker-processes", action="store_true",
                        help="run several episodes per worker process "
                             "(faster start; default: a fresh process per "
                             "episode)")
    parser.add_argument("--retry-raised", action="store_true",
                        help="run again the recorded episodes that raised "
                             "(e.g. after fixing the bug they hit)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true",
                        help="print the run's summary as one JSON line")


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that the same clean-up
    (stopping the workers) runs."""


def run_bench_tasks_command(args) -> int:
    """`novaplan bench tasks`; 0 when the grid is complete, 1 if episodes
    were lost (rerun to resume them), 2 on bad arguments, 130 or 143 when
    interrupted (Ctrl-C, SIGTERM: the workers are stopped too)."""
    import signal

    def terminated(signum, frame):
        raise _Terminated(f"signal {signum}")

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, terminated)
    try:
        summary = run_benchmark(
            out=args.out,
            tasks=_list_argument(args.task, known_task_names),
            methods=_list_argument(args.method, METHODS),
            severities=_list_argument(args.severity, SEVERITIES),
            trials=args.trials, workers=args.workers,
            executor=args.executor, address=args.address,
            seed_offset=args.seed_offset, record=args.record,
            max_sim_seconds=args.max_sim_seconds,
            episode_function=args.episode_function,
            fresh_process_per_episode=not args.reuse_worker_processes,
            retry_raised=args.retry_raised,
            show_progress=not args.no_progress)
    except BenchError as error:
        print(f"novaplan: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interruption:
        print(f"\nnovaplan: interrupted; the finished episodes are in "
              f"{args.out}; rerun with the same --out to resume",
              file=sys.stderr)
        return 143 if isinstance(interruption, _Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        for key, value in summary.items():
            print(f"{key}: {value}")
    return 0 if summary["complete"] else 1
