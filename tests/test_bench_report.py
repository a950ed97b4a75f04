"""The task benchmark's report: Wilson intervals, tables, CSV, figures."""

import contextlib
import csv
import io
import json
import tempfile
import unittest
from pathlib import Path

from novaplan_drake.bench.report import (
    REPORT_CSV,
    REPORT_MD,
    ROBUSTNESS_PNG,
    SUCCESS_PNG,
    aggregate,
    build_report,
    wilson_interval,
    write_report,
)
from novaplan_drake.bench.tasks import EPISODES_FILE, META_FILE, EpisodeLog
from novaplan_drake.cli import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def episode(method, severity, seed, success, **extra):
    record = {"task": "stacking", "method": method, "severity": severity,
              "seed": seed, "success": success,
              "progress": 1.0 if success else 0.5, "steps": 3 + seed % 2,
              "recoveries": seed % 3, "wall_seconds": 10.0,
              "episode_wall_seconds": 12.0, "error": None}
    record.update(extra)
    return record


def write_benchmark(out: Path):
    """novaplan 7/10 and novaflow 3/10 at default, 2 clean trials each,
    one novaflow episode that raised; two sessions of the runner."""
    with EpisodeLog(out / EPISODES_FILE) as log:
        for seed in range(10):
            log.append(episode("novaplan", "default", seed, seed < 7))
            if seed == 9:
                log.append(episode("novaflow", "default", seed, False,
                                   progress=0.0, error="RuntimeError: boom"))
            else:
                log.append(episode("novaflow", "default", seed, seed < 3))
        for seed in range(2):
            log.append(episode("novaplan", "clean", seed, True))
            log.append(episode("novaflow", "clean", seed, seed == 0))
    grid = {"tasks": ["stacking"], "methods": ["novaplan", "novaflow"],
            "severities": ["default"], "seeds": list(range(11))}
    sessions = [
        {"started_unix": 1000.0, "ended_unix": 2800.0, "executor": "process",
         "workers": 2, "episodes_run": 20, "episodes_lost": 0, "grid": grid,
         "started_at": "a", "ended_at": "b",
         "code": {"commit": "1f5fb2b" + "0" * 33, "dirty": True}},
        {"started_unix": 5000.0, "ended_unix": 5600.0, "executor": "ray",
         "workers": 2, "episodes_run": 4, "episodes_lost": 0,
         "grid": dict(grid, severities=["clean"], seeds=[0, 1]),
         "started_at": "c", "ended_at": "d"}]
    (out / META_FILE).write_text(json.dumps({"sessions": sessions}))


class TestWilson(unittest.TestCase):
    def test_known_values(self):
        """7/10 -> [0.397, 0.892]; 0/10, 10/10, 5/10 and 0 trials."""
        for successes, trials, expected in [
                (7, 10, (0.397, 0.892)), (0, 10, (0.0, 0.278)),
                (10, 10, (0.722, 1.0)), (5, 10, (0.237, 0.763)),
                (1, 1, (0.207, 1.0))]:
            low, high = wilson_interval(successes, trials)
            self.assertAlmostEqual(low, expected[0], places=3)
            self.assertAlmostEqual(high, expected[1], places=3)
        self.assertEqual(wilson_interval(0, 0), (0.0, 1.0))
        with self.assertRaises(ValueError):
            wilson_interval(3, 2)

    def test_the_estimate_lies_inside_its_interval(self):
        """Exactly, at 0/n and n/n too: round-off left 0/7 a lower bound of
        3e-17 and 10/10 an upper one of 1 - 1e-16, and the figure's error
        bars (estimate minus bound) refused the negative lengths."""
        for trials in range(1, 31):
            self.assertEqual(wilson_interval(0, trials)[0], 0.0)
            self.assertEqual(wilson_interval(trials, trials)[1], 1.0)
            for successes in range(trials + 1):
                low, high = wilson_interval(successes, trials)
                self.assertLessEqual(low, successes / trials)
                self.assertGreaterEqual(high, successes / trials)


class TestReport(unittest.TestCase):
    def test_rows_by_task_method_severity(self):
        """One row per task x method x severity, methods in order."""
        records = [episode("novaflow", "hard", 0, False),
                   episode("novaplan", "hard", 0, True),
                   episode("novaplan", "clean", 0, True),
                   episode("novaplan", "clean", 1, False)]
        rows = aggregate(records)
        self.assertEqual([(r["method"], r["severity"]) for r in rows],
                         [("novaplan", "clean"), ("novaplan", "hard"),
                          ("novaflow", "hard")])
        self.assertEqual(rows[0]["trials"], 2)
        self.assertEqual(rows[0]["successes"], 1)
        self.assertAlmostEqual(rows[0]["mean_progress"], 0.75)
        self.assertAlmostEqual(rows[0]["mean_recoveries"], 0.5)

    def test_files_are_written_with_the_right_rows(self):
        """report.md, report.csv, the figures and --json agree."""
        with tempfile.TemporaryDirectory() as folder:
            out = Path(folder)
            write_benchmark(out)
            # A torn last line must not stop the report.
            with open(out / EPISODES_FILE, "a") as f:
                f.write('{"task": "stack')
            report = write_report(out)

            self.assertEqual(report["episodes"], 24)
            self.assertEqual(report["bad_lines"], 1)
            rows = {(r["method"], r["severity"]): r for r in report["rows"]}
            self.assertEqual(len(rows), 4)
            novaplan = rows["novaplan", "default"]
            self.assertEqual((novaplan["successes"], novaplan["trials"]),
                             (7, 10))
            self.assertAlmostEqual(novaplan["wilson_low"], 0.397, places=3)
            self.assertAlmostEqual(novaplan["mean_wall_seconds"], 12.0)
            self.assertEqual(rows["novaflow", "default"]["raised"], 1)

            markdown = (out / REPORT_MD).read_text()
            self.assertIn("| stacking | novaplan | default | 10 | 7 | "
                          "0.70 [0.40, 0.89] |", markdown)
            self.assertIn("| stacking | novaflow | default | 10 | 3 | "
                          "0.30 [0.11, 0.60] |", markdown)
            self.assertIn("## Robustness", markdown)
            self.assertIn("| stacking | novaplan | 2/2 [0.34, 1.00] | "
                          "7/10 [0.40, 0.89] |", markdown)
            # 24 episodes in 1800 s + 600 s of sessions.
            self.assertIn("**36.0 episodes per hour**", markdown)
            # Each session says which code ran it (the second predates
            # the record).
            self.assertIn("| 2 | 20 | 1800 | 40.0 | 1f5fb2b+changes |",
                          markdown)
            self.assertIn("| 2 | 4 | 600 | 24.0 | ? |", markdown)
            self.assertAlmostEqual(report["throughput"]["episodes_per_hour"],
                                   36.0)
            self.assertIn("`stacking_novaflow_default_9`: RuntimeError: "
                          "boom", markdown)
            # Seed 10 was planned in the first session but never recorded.
            self.assertEqual(report["missing"],
                             ["stacking_novaflow_default_10",
                              "stacking_novaplan_default_10"])

            with open(out / REPORT_CSV, newline="") as f:
                csv_rows = list(csv.DictReader(f))
            self.assertEqual([(r["method"], r["severity"], r["successes"])
                              for r in csv_rows],
                             [("novaplan", "clean", "2"),
                              ("novaplan", "default", "7"),
                              ("novaflow", "clean", "1"),
                              ("novaflow", "default", "3")])
            for name in (SUCCESS_PNG, ROBUSTNESS_PNG):
                self.assertEqual((out / name).read_bytes()[:8], PNG_MAGIC)

            stdout = io.StringIO()
            with contextlib.redirect_stdout(stdout):
                self.assertEqual(main(["bench", "report", folder,
                                       "--json"]), 0)
            printed = json.loads(stdout.getvalue())
            self.assertEqual(printed["rows"], json.loads(json.dumps(
                report["rows"])))

    def test_a_task_at_one_severity_has_no_robustness_row(self):
        """Only tasks run at several severities get a curve."""
        records = [episode("novaplan", severity, seed, True)
                   for severity in ("clean", "default") for seed in (0, 1)]
        records += [dict(episode("novaplan", "default", seed, False),
                         task="sorting") for seed in (0, 1)]
        with tempfile.TemporaryDirectory() as folder:
            out = Path(folder)
            with EpisodeLog(out / EPISODES_FILE) as log:
                for record in records:
                    log.append(record)
            report = build_report(out)
        self.assertEqual(set(report["robustness"]), {"stacking"})
        self.assertEqual(set(report["robustness"]["stacking"]["novaplan"]),
                         {"clean", "default"})

    def test_several_folders_are_one_report(self):
        """Two folders: the later one's record of an episode wins, the
        other episodes of both count, the sessions of both are listed and
        the files go to --out."""
        with tempfile.TemporaryDirectory() as folder:
            first, second, out = (Path(folder) / n for n in ("a", "b", "c"))
            first.mkdir()
            write_benchmark(first)
            second.mkdir()
            before = build_report(first)
            # A rerun of one failed novaplan episode that now succeeds,
            # and one new seed.
            records = [json.loads(line) for line in (
                first / EPISODES_FILE).read_text().splitlines()]
            failed = next(r for r in records if r["method"] == "novaplan"
                          and r["severity"] == "default"
                          and not r["success"])
            rerun = dict(failed, success=True)
            extra = dict(failed, seed=99, success=False)
            with open(second / EPISODES_FILE, "w") as f:
                for record in (rerun, extra):
                    f.write(json.dumps(record) + "\n")
            stdout = io.StringIO()
            with contextlib.redirect_stdout(stdout):
                self.assertEqual(main(["bench", "report", str(first),
                                       str(second), "--out", str(out),
                                       "--json"]), 0)
            report = json.loads(stdout.getvalue())
            self.assertEqual(report["episodes"], before["episodes"] + 1)
            self.assertEqual(report["superseded"], 1)
            rows = {(r["method"], r["severity"]): r for r in report["rows"]}
            novaplan = rows["novaplan", "default"]
            self.assertEqual((novaplan["successes"], novaplan["trials"]),
                             (8, 11))
            self.assertTrue((out / REPORT_MD).exists())
            self.assertIn(str(second), (out / REPORT_MD).read_text())
            self.assertFalse((second / REPORT_MD).exists())

    def test_missing_folder_is_an_error(self):
        """A folder without episodes.jsonl is a clean CLI error."""
        with tempfile.TemporaryDirectory() as folder:
            with contextlib.redirect_stderr(io.StringIO()):
                self.assertEqual(main(["bench", "report", folder]), 2)


if __name__ == "__main__":
    unittest.main()
