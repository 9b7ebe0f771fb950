"""benchmarks/suite_time.py on one test file: the subsets it runs, their counts, its files."""

import json
import os

import pytest

import suite_time


HAND_BUILT = """import time

import pytest


def test_one():
    pass


def test_two():
    time.sleep(0.02)


@pytest.mark.slow
def test_slow():
    time.sleep(0.05)


@pytest.mark.skip(reason="a skip is counted apart")
def test_skipped():
    pass
"""


@pytest.mark.slow
def test_the_fast_subset_and_the_whole_suite_are_counted_and_written(tmp_path):
    # a hand-built file of known counts, in a folder of its own: pytest runs it with the Makefile's flags and
    # without the project's conftest, whose imports (torch) each xdist worker would pay for nothing here
    tests = tmp_path / "hand"
    tests.mkdir()
    (tests / "test_hand.py").write_text(HAND_BUILT)
    (tests / "conftest.py").write_text('def pytest_configure(config):\n'
                                       '    config.addinivalue_line("markers", "slow: a slow one")\n')
    suite_time.main(suite_time.Config(full=True, output=str(tmp_path / "times"), paths=(str(tests),),
                                      reference_iterations=1000))
    with open(tmp_path / "times.json") as f:
        written = json.load(f)
    rows, reference = written["rows"], written["reference"]
    assert reference["iterations"] == 1000 and reference["before_s"] >= 0 and reference["after_s"] >= 0
    fast, whole = rows["fast subset"], rows["whole suite"]
    assert (fast["passed"], fast["skipped"], whole["passed"], whole["skipped"]) == (2, 1, 3, 1)
    assert fast["seconds"] > 0 and whole["seconds"] > 0
    table = (tmp_path / "times.md").read_text()
    assert f"`python benchmarks/suite_time.py --full --paths {tests}`" in table
    assert "| fast subset | `make test-fast` (`pytest -n auto -m 'not slow'`) | 2 |" in table
    assert "| whole suite | `make test` (`pytest -n auto --dist loadgroup`) | 3 |" in table
    assert (f"a pure-Python loop of 1,000 additions took {reference['before_s']:.2f} s before the suites and "
            f"{reference['after_s']:.2f} s after") in table
    # where the seconds go: the sleeps at least, by file and by test, the slowest first
    assert fast["slowest"][0][0].endswith("test_hand.py::test_two") and fast["slowest"][0][1] >= 0.02
    assert [test.split("::")[-1] for test, _ in whole["slowest"][:2]] == ["test_slow", "test_two"]
    ((path, seconds),) = whole["by_file"].items()
    assert path.endswith("test_hand.py") and seconds >= 0.07
    assert f"summed over its {os.cpu_count()} workers, {whole['test_seconds']:.1f} s of the " in table
    assert f"| {path} | {seconds:.1f} | 100% |" in table and f"| `{whole['slowest'][0][0]}` |" in table


def test_each_tests_phases_add_up_by_test_and_by_file():
    report = """============================= slowest durations ==============================
2.50s call     tests/test_a.py::test_x[1]
0.50s setup    tests/test_a.py::test_x[1]
1.25s call     tests/test_b.py::test_y
0.01s teardown tests/test_a.py::test_z

(3 durations < 0.005s hidden.  Use -vv to show these durations.)
"""
    seconds = suite_time.durations(report)
    assert seconds == {"tests/test_a.py::test_x[1]": 3.0, "tests/test_b.py::test_y": 1.25, "tests/test_a.py::test_z": 0.01}
    assert suite_time.where_the_time_goes(seconds) == {
        "test_seconds": 4.26, "by_file": {"tests/test_a.py": 3.01, "tests/test_b.py": 1.25},
        "slowest": [["tests/test_a.py::test_x[1]", 3.0], ["tests/test_b.py::test_y", 1.25], ["tests/test_a.py::test_z", 0.01]]}


def test_the_flags_are_the_makefiles(tmp_path):
    makefile = tmp_path / "Makefile"
    makefile.write_text('test: $(STAMP)\n\t$(BIN)/python -m pytest -n 3\n\ntest-fast: x\n\t$(BIN)/python -m pytest -m "not slow"\n')
    assert suite_time.make_flags("test", str(makefile)) == ["-n", "3"]
    assert suite_time.make_flags("test-fast", str(makefile)) == ["-m", "not slow"]
    assert suite_time.make_flags("test") == ["-n", "auto", "--dist", "loadgroup"]
    assert suite_time.make_flags("test-fast") == ["-n", "auto", "-m", "not slow"]
    assert [suite_time.workers(flags) for flags in (["-n", "3"], ["-m", "not slow"], ["-n", "auto"])] == [
        3, 1, os.cpu_count()]
