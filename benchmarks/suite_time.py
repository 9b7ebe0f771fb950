"""How long the test suite takes: the fast subset (`make test-fast`) and, with --full, the whole
suite (`make test`), each run once from a clean start in its own process, with the flags that the
Makefile gives pytest.

    python benchmarks/suite_time.py            # the fast subset
    python benchmarks/suite_time.py --full     # ... and the whole suite (several minutes)

Nothing else should run beside it: the figures are wall seconds on this machine. Writes
<output>.json and <output>.md, with where the last suite's seconds go (by test file, the slowest
tests), from pytest's --durations report.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass

import tyro

from common import make_folder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGETS = {"fast subset": "test-fast", "whole suite": "test"}  # the Makefile's target of each


def make_flags(target: str, makefile: str = os.path.join(ROOT, "Makefile")) -> list[str]:
    """The flags that `make <target>` gives pytest (its recipe's `python -m pytest ...` line)."""
    with open(makefile) as f:
        recipe = re.search(rf"^{re.escape(target)}:.*\n\t.*-m pytest(.*)$", f.read(), re.MULTILINE)
    return shlex.split(recipe.group(1))


@dataclass
class Config:
    full: bool = False
    """time the whole suite as well as the fast subset"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "suite_time")
    """where to write the results (.json and .md are added)"""
    paths: tuple[str, ...] = ()
    """test files or folders to run, relative to the project or absolute (default: all of tests/)"""
    reference_iterations: int = 10_000_000
    """additions of the pure-Python loop timed before and after the suites, the machine's speed beside them"""


def reference_seconds(iterations: int) -> float:
    """A pure-Python loop's seconds: one core's speed as the host lends it. The same loop takes from one to
    nearly two times as long from one hour to the next on a shared host, and the suite with it, so suites
    timed at unlike speeds do not compare."""
    start, total = time.perf_counter(), 0
    for i in range(iterations):
        total += i
    return time.perf_counter() - start


SLOWEST = 10  # tests listed by their seconds in the table


def durations(stdout: str) -> dict[str, float]:
    """Each test's seconds (its setup, call and teardown) from pytest's --durations=0 report; the
    phases under 5 ms, which pytest leaves out, count as nothing."""
    seconds: dict[str, float] = {}
    for number, test in re.findall(r"^(\d+\.\d+)s (?:setup|call|teardown) +(\S+)$", stdout, re.MULTILINE):
        seconds[test] = seconds.get(test, 0.0) + float(number)
    return seconds


def where_the_time_goes(seconds: dict[str, float]) -> dict:
    """The tests' seconds summed over every worker, by test file, and the slowest tests."""
    by_file: dict[str, float] = {}
    for test, value in seconds.items():
        path = test.split("::")[0]
        by_file[path] = by_file.get(path, 0.0) + value
    ranked = sorted(by_file.items(), key=lambda item: -item[1])
    slowest = sorted(seconds.items(), key=lambda item: -item[1])[:SLOWEST]
    return {"test_seconds": round(sum(seconds.values()), 2), "by_file": {f: round(v, 2) for f, v in ranked},
            "slowest": [[test, round(value, 2)] for test, value in slowest]}


def time_pytest(flags: list[str]) -> dict:
    """Run pytest with `flags` in a process of its own; its wall seconds, its counts and where its
    tests' seconds go."""
    started = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=0", *flags],
                            cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    last = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else ""
    counts = {name: int(number) for number, name in re.findall(r"(\d+) (passed|failed|skipped|errors?)", last)}
    if result.returncode != 0:
        failures = [line for line in result.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))]
        sys.exit("\n".join([f"suite_time.py: pytest {' '.join(flags)} failed (exit {result.returncode}): {last}",
                             *failures]))
    return {"seconds": round(seconds, 1), "passed": counts.get("passed", 0), "skipped": counts.get("skipped", 0),
            **where_the_time_goes(durations(result.stdout))}


def main(config: Config) -> None:
    make_folder("suite_time.py", os.path.dirname(config.output) or ".", "--output")
    rows, before = {}, reference_seconds(config.reference_iterations)
    for name, target in TARGETS.items():
        if target == "test-fast" or config.full:
            rows[name] = time_pytest([*make_flags(target), *config.paths])
            print(f"{name}: {rows[name]['passed']} tests passed in {rows[name]['seconds']:.1f} s", flush=True)
    reference = {"iterations": config.reference_iterations, "before_s": round(before, 2),
                 "after_s": round(reference_seconds(config.reference_iterations), 2)}
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    with open(config.output + ".json", "w") as f:
        json.dump({"machine": machine, "rows": rows, "reference": reference}, f, indent=2)
    write_table(config, machine, rows, reference)


def workers(flags: list[str]) -> int:
    """How many pytest-xdist workers `flags` start (-n N, or -n auto: one a core); 1 without -n."""
    if "-n" not in flags:
        return 1
    number = flags[flags.index("-n") + 1]
    return os.cpu_count() if number == "auto" else int(number)


def write_table(config: Config, machine: str, rows: dict, reference: dict) -> None:
    command = " ".join(["python benchmarks/suite_time.py", *(["--full"] if config.full else []),
                        *(["--paths", *config.paths] if config.paths else [])])
    lines = ["# The test suite's wall time", "", f"`{command}` on {machine}, nothing else running; each in a "
             "process of its own.", "",
             "| what | command | tests | wall seconds |", "|-|-|-|-|"]
    for name, row in rows.items():
        command = " ".join(["pytest", *(shlex.quote(flag) for flag in make_flags(TARGETS[name]))])
        lines.append(f"| {name} | `make {TARGETS[name]}` (`{command}`) | {row['passed']} | {row['seconds']:.1f} |")
    lines += ["", f"The machine's speed beside them: a pure-Python loop of {reference['iterations']:,} additions took "
              f"{reference['before_s']:.2f} s before the suites and {reference['after_s']:.2f} s after (it varies with "
              "the host's load; compare suites timed at like speeds)."]
    name, row = list(rows.items())[-1]
    count = workers(make_flags(TARGETS[name]))
    lines += ["", f"Where the {name}'s seconds go: its tests' seconds (setup, call and teardown, from pytest's "
              f"`--durations=0`) summed over its {count} workers, {row['test_seconds']:.1f} s of the "
              f"{count * row['seconds']:.1f} s they had ({count} x {row['seconds']:.1f} s of wall time); the rest is "
              "their start-up, their collection and their waits.", "",
              "| test file | seconds | share |", "|-|-|-|"]
    total = max(row["test_seconds"], 1e-9)
    shown = {path: value for path, value in row["by_file"].items() if value >= 0.05 * total}
    lines += [f"| {path} | {value:.1f} | {value / total:.0%} |" for path, value in shown.items()]
    rest = [value for path, value in row["by_file"].items() if path not in shown]
    if rest:
        lines.append(f"| the other {len(rest)} files | {sum(rest):.1f} | {sum(rest) / total:.0%} |")
    lines += ["", f"The slowest {len(row['slowest'])} tests:", "", "| test | seconds |", "|-|-|"]
    lines += [f"| `{test}` | {value:.1f} |" for test, value in row["slowest"]]
    with open(config.output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Config))
