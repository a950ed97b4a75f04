"""`novaplan bench report DIR`: the task benchmark's tables and figures.

Reads DIR/episodes.jsonl (and DIR/run_meta.json) as `novaplan bench tasks`
wrote them and writes:

    DIR/report.md        by task x method x severity: trials, successes,
                         success rate with its 95% Wilson score interval,
                         mean progress, steps, recoveries and wall time per
                         episode; success by severity (when there are
                         several); throughput; missing and raised episodes
    DIR/report.csv       the same rows
    DIR/success.png      grouped bars of success by task and method, with
                         Wilson intervals as error bars
    DIR/robustness.png   success by severity for each task and method
                         (when there are several severities)

`novaplan bench report DIR DIR2 ... [--out OUT]` reports several folders
as one (runs made in pieces: other seeds, other machines, a rerun of some
episodes on newer code): an episode recorded in more than one folder is
taken from the last folder given, and the sessions of all are listed. The
files then go to OUT (default: the first folder).

The Wilson interval rather than the normal one: at 10 trials and rates
near 0 or 1 the normal interval leaves [0, 1] and collapses to a point at
10/10; Wilson's stays inside and keeps an honest width.
"""

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path

from novaplan_drake.bench.tasks import (
    EPISODES_FILE,
    METHODS,
    SEVERITIES,
    EpisodeKey,
    read_episode_records,
    read_run_meta,
    summarise_sessions,
)

# The two-sided 95% quantile of the standard normal.
Z_95 = 1.959963984540054

REPORT_MD = "report.md"
REPORT_CSV = "report.csv"
SUCCESS_PNG = "success.png"
ROBUSTNESS_PNG = "robustness.png"

CSV_COLUMNS = ("task", "method", "severity", "trials", "successes",
               "success_rate", "wilson_low", "wilson_high", "mean_progress",
               "mean_steps", "mean_recoveries", "mean_wall_seconds",
               "mean_episode_sim_wall_seconds", "raised")


def _code_label(code) -> str:
    """A session's code as the report names it: the short commit, with
    '+changes' for a checkout with uncommitted changes; '?' if unknown."""
    if not isinstance(code, dict) or not code.get("commit"):
        version = code.get("package_version") if isinstance(code, dict) \
            else None
        return f"version {version}" if version else "?"
    return code["commit"][:7] + ("+changes" if code.get("dirty") else "")


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple:
    """The Wilson score interval of a binomial proportion.

    With no trials nothing is known: (0, 1).
    """
    if trials <= 0:
        return (0.0, 1.0)
    if not 0 <= successes <= trials:
        raise ValueError(f"{successes} successes of {trials} trials")
    p = successes / trials
    z2 = z * z
    denominator = 1.0 + z2 / trials
    centre = (p + z2 / (2 * trials)) / denominator
    half_width = (z / denominator) * math.sqrt(
        p * (1 - p) / trials + z2 / (4 * trials * trials))
    # At 0/n the lower bound is exactly 0 and at n/n the upper exactly 1;
    # round-off leaves 3e-17 and 1 - 1e-16 (0/7, 10/10), which put the
    # estimate outside its own interval and made matplotlib's error bars
    # refuse the figure.
    low = 0.0 if successes == 0 else max(0.0, centre - half_width)
    high = 1.0 if successes == trials else min(1.0, centre + half_width)
    return (low, high)


def _order(values, preferred) -> list:
    """Known names in their canonical order, then the rest sorted."""
    values = set(values)
    return ([v for v in preferred if v in values]
            + sorted(values - set(preferred)))


def _mean(values):
    values = [float(v) for v in values
              if isinstance(v, (int, float)) and not isinstance(v, bool)
              and math.isfinite(v)]
    return statistics.fmean(values) if values else None


def aggregate(records: list) -> list:
    """One row per task x method x severity (a list of dicts)."""
    groups = {}
    for record in records:
        key = EpisodeKey.from_record(record)
        groups.setdefault((key.task, key.method, key.severity),
                          []).append(record)
    tasks = _order({t for t, _, _ in groups}, ())
    methods = _order({m for _, m, _ in groups}, METHODS)
    severities = _order({s for _, _, s in groups}, SEVERITIES)
    rows = []
    for task in tasks:
        for method in methods:
            for severity in severities:
                group = groups.get((task, method, severity))
                if not group:
                    continue
                trials = len(group)
                successes = sum(bool(r.get("success")) for r in group)
                low, high = wilson_interval(successes, trials)
                rows.append({
                    "task": task, "method": method, "severity": severity,
                    "trials": trials, "successes": successes,
                    "success_rate": successes / trials,
                    "wilson_low": low, "wilson_high": high,
                    "mean_progress": _mean(r.get("progress") for r in group),
                    "mean_steps": _mean(r.get("steps") for r in group),
                    "mean_recoveries": _mean(r.get("recoveries")
                                             for r in group),
                    # The runner's measure: build + simulate + score.
                    "mean_wall_seconds": _mean(
                        r.get("episode_wall_seconds", r.get("wall_seconds"))
                        for r in group),
                    # The episode's own (simulation loop only).
                    "mean_episode_sim_wall_seconds": _mean(
                        r.get("wall_seconds") for r in group),
                    "raised": sum(r.get("error") is not None for r in group),
                })
    return rows


def robustness(rows: list) -> dict:
    """{task: {method: {severity: row}}} for the tasks whose rows span
    several severities (a task run at one severity has no curve)."""
    table = {}
    for row in rows:
        table.setdefault(row["task"], {}).setdefault(
            row["method"], {})[row["severity"]] = {
                k: row[k] for k in ("trials", "successes", "success_rate",
                                    "wilson_low", "wilson_high")}
    return {task: methods for task, methods in table.items()
            if len({severity for by_severity in methods.values()
                    for severity in by_severity}) >= 2}


def missing_episodes(records: list, meta: dict) -> list:
    """Names of the planned episodes (every session's grid) not recorded."""
    recorded = {EpisodeKey.from_record(r) for r in records}
    planned = set()
    for session in meta.get("sessions", []):
        grid = session.get("grid", {})
        for task in grid.get("tasks", []):
            for method in grid.get("methods", []):
                for severity in grid.get("severities", []):
                    for seed in grid.get("seeds", []):
                        planned.add(EpisodeKey(task, method, severity,
                                               int(seed)))
    return [key.name for key in sorted(planned - recorded)]


def read_folders(folders):
    """(EpisodeRecords, run meta) of one or more benchmark folders: per
    episode key the record of the last folder that has it, and every
    folder's sessions (the planned grids of all)."""
    folders = [Path(folder) for folder in folders]
    merged = read_episode_records(folders[0] / EPISODES_FILE)
    meta = dict(read_run_meta(folders[0]))
    meta["sessions"] = list(meta.get("sessions", []))
    for folder in folders[1:]:
        later = read_episode_records(folder / EPISODES_FILE)
        replaced = later.keys()
        kept = [r for r in merged.records
                if EpisodeKey.from_record(r) not in replaced]
        merged.superseded += len(merged.records) - len(kept)
        merged.records = kept + later.records
        merged.bad_lines += later.bad_lines
        merged.duplicates += later.duplicates
        merged.superseded += later.superseded
        meta["sessions"] += read_run_meta(folder).get("sessions", [])
    return merged, meta


def build_report(out, *more) -> dict:
    """The aggregate of DIR, or of several folders (see the module
    docstring; what --json prints)."""
    out = Path(out)
    episodes, meta = read_folders((out,) + more)
    rows = aggregate(episodes.records)
    sessions = meta.get("sessions", [])
    throughput = summarise_sessions(sessions) if sessions else {}
    throughput["sessions"] = [
        {k: s.get(k) for k in ("started_at", "ended_at", "executor",
                               "address", "workers", "episodes_run",
                               "episodes_lost", "machine")}
        | {"wall_seconds": s.get("ended_unix", s["started_unix"])
           - s["started_unix"],
           "episodes_per_hour": _per_hour(
               s.get("episodes_run", 0),
               s.get("ended_unix", s["started_unix"])
               - s["started_unix"]),
           "code": _code_label(s.get("code"))}
        for s in sessions]
    if not sessions and episodes.records:
        # No run_meta.json: the span of the episodes themselves.
        starts = [r["started_unix"] for r in episodes.records
                  if "started_unix" in r]
        ends = [r["finished_unix"] for r in episodes.records
                if "finished_unix" in r]
        if starts and ends:
            throughput.update(episodes_run=len(episodes.records),
                              wall_seconds=max(ends) - min(starts),
                              episodes_per_hour=_per_hour(
                                  len(episodes.records),
                                  max(ends) - min(starts)))
    raised = [{"episode": EpisodeKey.from_record(r).name,
               "error": r["error"]}
              for r in episodes.records if r.get("error") is not None]
    return {
        "out": str(out),
        "folders": [str(Path(folder)) for folder in (out,) + more],
        "episodes": len(episodes.records),
        "bad_lines": episodes.bad_lines,
        "duplicates": episodes.duplicates,
        "superseded": episodes.superseded,
        "rows": rows,
        "robustness": robustness(rows),
        "throughput": throughput,
        "missing": missing_episodes(episodes.records, meta),
        "raised": raised,
    }


def _per_hour(episodes, seconds):
    return 3600.0 * episodes / seconds if seconds and seconds > 0 else None


# ---------------------------------------------------------------------------
# Writers


def _number(value, digits=2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _rate(row) -> str:
    return (f"{row['success_rate']:.2f} "
            f"[{row['wilson_low']:.2f}, {row['wilson_high']:.2f}]")


def format_markdown(report: dict) -> str:
    folders = report.get("folders", [report["out"]])
    source = (f"`{EPISODES_FILE}`" if len(folders) < 2 else
              f"the `{EPISODES_FILE}` of {', '.join(folders)} (an episode "
              f"in several from the last)")
    lines = ["# Task benchmark", "",
             f"{report['episodes']} episodes from {source}. "
             "Success is judged on ground truth; the interval is the 95% "
             "Wilson score interval. Wall time is per episode (build, "
             "simulate, score).", ""]
    lines += ["| task | method | severity | trials | successes | "
              "success [95% CI] | progress | steps | recoveries | "
              "wall s | raised |",
              "|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|"]
    for row in report["rows"]:
        lines.append(
            f"| {row['task']} | {row['method']} | {row['severity']} | "
            f"{row['trials']} | {row['successes']} | {_rate(row)} | "
            f"{_number(row['mean_progress'])} | "
            f"{_number(row['mean_steps'], 1)} | "
            f"{_number(row['mean_recoveries'], 1)} | "
            f"{_number(row['mean_wall_seconds'], 1)} | {row['raised']} |")
    if report["robustness"]:
        severities = _order({row["severity"] for row in report["rows"]},
                            SEVERITIES)
        lines += ["", "## Robustness: success by severity", "",
                  "| task | method | " + " | ".join(severities) + " |",
                  "|---|---|" + "---|" * len(severities)]
        for task, methods in report["robustness"].items():
            for method, by_severity in methods.items():
                cells = []
                for severity in severities:
                    cell = by_severity.get(severity)
                    cells.append(
                        "-" if cell is None else
                        f"{cell['successes']}/{cell['trials']} "
                        f"[{cell['wilson_low']:.2f}, "
                        f"{cell['wilson_high']:.2f}]")
                lines.append(f"| {task} | {method} | "
                             + " | ".join(cells) + " |")
    throughput = report["throughput"]
    if throughput.get("episodes_run"):
        lines += ["", "## Throughput", "",
                  f"{throughput['episodes_run']} episodes in "
                  f"{throughput['wall_seconds']:.0f} s of run wall time: "
                  f"**{_number(throughput['episodes_per_hour'], 1)} "
                  "episodes per hour**.", ""]
        if throughput.get("sessions"):
            lines += ["| started | executor | workers | episodes | "
                      "wall s | episodes/hour | code |",
                      "|---|---|---:|---:|---:|---:|---|"]
            for s in throughput["sessions"]:
                lines.append(
                    f"| {s['started_at']} | {s['executor']} | "
                    f"{s['workers']} | {s['episodes_run']} | "
                    f"{s['wall_seconds']:.0f} | "
                    f"{_number(s['episodes_per_hour'], 1)} | "
                    f"{s['code']} |")
    if report["missing"]:
        lines += ["", f"## Missing: {len(report['missing'])} planned "
                      "episodes not recorded", "",
                  "Rerun `novaplan bench tasks` with the same `--out` to "
                  "run them: " + ", ".join(report["missing"][:20])
                  + (" ..." if len(report["missing"]) > 20 else "")]
    if report["raised"]:
        lines += ["", f"## Episodes that raised ({len(report['raised'])})",
                  "", "They count as failed. The traceback is in the run "
                      "directory's error.txt.", ""]
        for item in report["raised"][:50]:
            error = item["error"].replace("|", "\\|").splitlines()[0]
            lines.append(f"- `{item['episode']}`: {error}")
    if report["bad_lines"] or report["duplicates"] or report["superseded"]:
        lines += ["", f"Skipped {report['bad_lines']} unreadable and "
                      f"{report['duplicates']} duplicate lines; "
                      f"{report['superseded']} raised episodes were "
                      "superseded by their rerun."]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row[k] is None else row[k])
                             for k in CSV_COLUMNS})


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only; no display on a benchmark machine
    import matplotlib.pyplot as plt
    return plt


def plot_success(path: Path, rows: list):
    """Grouped bars: one group per task (and severity), a bar per method."""
    plt = _pyplot()
    severities = _order({r["severity"] for r in rows}, SEVERITIES)
    groups = []
    for row in rows:
        group = ((row["task"], row["severity"]) if len(severities) > 1
                 else (row["task"],))
        if group not in groups:
            groups.append(group)
    methods = _order({r["method"] for r in rows}, METHODS)
    by_cell = {(r["task"], r["severity"], r["method"]): r for r in rows}
    width = 0.8 / max(len(methods), 1)
    figure, axes = plt.subplots(figsize=(
        max(4.0, 1.5 + 0.4 * len(groups) * max(len(methods), 1)), 3.6))
    for m, method in enumerate(methods):
        xs, heights, low_errors, high_errors, labels = [], [], [], [], []
        for g, group in enumerate(groups):
            task = group[0]
            for severity in ([group[1]] if len(group) > 1 else severities):
                row = by_cell.get((task, severity, method))
                if row is None:
                    continue
                xs.append(g + (m - (len(methods) - 1) / 2) * width)
                heights.append(row["success_rate"])
                low_errors.append(max(0.0, row["success_rate"]
                                      - row["wilson_low"]))
                high_errors.append(max(0.0, row["wilson_high"]
                                       - row["success_rate"]))
                labels.append(f"{row['successes']}/{row['trials']}")
        bars = axes.bar(xs, heights, width * 0.95, label=method,
                        yerr=[low_errors, high_errors], capsize=3)
        axes.bar_label(bars, labels=labels, fontsize=7, padding=2)
    axes.set_xticks(range(len(groups)))
    # Task names are long: turned, so that a dozen groups stay readable.
    axes.set_xticklabels(["\n".join(group) for group in groups],
                         rotation=30, ha="right")
    axes.set_ylim(0.0, 1.15)
    axes.set_ylabel("success rate (95% Wilson)")
    axes.set_title("Success by task and method")
    axes.legend(fontsize=7, loc="upper right")
    axes.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_robustness(path: Path, table: dict):
    """Success against severity, a line per task and method."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(5.0, 3.6))
    present = set()
    for methods in table.values():
        for by_severity in methods.values():
            present |= set(by_severity)
    severities = _order(present, SEVERITIES)
    lines = [(task, method, by_severity)
             for task, methods in table.items()
             for method, by_severity in methods.items()]
    for index, (task, method, by_severity) in enumerate(lines):
        # A small sideways shift per line, so error bars don't overlap.
        shift = 0.04 * (index - (len(lines) - 1) / 2)
        points = [(i + shift, by_severity[s])
                  for i, s in enumerate(severities) if s in by_severity]
        xs = [x for x, _ in points]
        ys = [cell["success_rate"] for _, cell in points]
        errors = [[max(0.0, cell["success_rate"] - cell["wilson_low"])
                   for _, cell in points],
                  [max(0.0, cell["wilson_high"] - cell["success_rate"])
                   for _, cell in points]]
        label = method if len(table) == 1 else f"{task} {method}"
        axes.errorbar(xs, ys, yerr=errors, marker="o", capsize=3,
                      label=label)
    axes.set_xticks(range(len(severities)))
    axes.set_xticklabels(severities)
    axes.set_xlabel("video artifact severity")
    axes.set_ylabel("success rate (95% Wilson)")
    axes.set_ylim(-0.05, 1.1)
    axes.set_title("Robustness")
    axes.legend(fontsize=7)
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def write_report(out, *more, to=None) -> dict:
    """Writes report.md, report.csv and the figures into DIR (or `to`);
    returns the aggregate (with the paths written under "files"). With
    more folders, they are reported as one (see the module docstring)."""
    out = Path(out)
    for folder in (out,) + tuple(Path(m) for m in more):
        if not (folder / EPISODES_FILE).exists():
            raise FileNotFoundError(
                f"{folder / EPISODES_FILE} does not exist; run `novaplan "
                f"bench tasks --out {folder}`")
    report = build_report(out, *more)
    out = Path(to) if to is not None else out
    out.mkdir(parents=True, exist_ok=True)
    files = {"markdown": out / REPORT_MD, "csv": out / REPORT_CSV}
    files["markdown"].write_text(format_markdown(report))
    write_csv(files["csv"], report["rows"])
    if report["rows"]:
        files["success_figure"] = out / SUCCESS_PNG
        plot_success(files["success_figure"], report["rows"])
    if report["robustness"]:
        files["robustness_figure"] = out / ROBUSTNESS_PNG
        plot_robustness(files["robustness_figure"], report["robustness"])
    report["files"] = {k: str(v) for k, v in files.items()}
    return report


def add_bench_report_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("dir", nargs="+",
                        help="the folder `novaplan bench tasks --out` "
                             "wrote; several are reported as one (an "
                             "episode in more than one is taken from the "
                             "last)")
    parser.add_argument("--out", default=None,
                        help="where to write the report's files (default: "
                             "the first folder)")
    parser.add_argument("--json", action="store_true",
                        help="print the aggregate as one JSON object")


def run_bench_report_command(args) -> int:
    """`novaplan bench report DIR [DIR ...] [--out OUT] [--json]`."""
    report = write_report(*args.dir, to=args.out)
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        sys.stdout.write(format_markdown(report))
        print(f"\nwrote {', '.join(report['files'].values())}")
    return 0
