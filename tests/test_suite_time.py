"""benchmarks/suite_time.py on one test file: the subsets it runs, their counts, its files."""

import json

import pytest

import suite_time


@pytest.mark.slow
def test_the_fast_subset_and_the_whole_suite_are_counted_and_written(tmp_path):
    # test_checkpoints.py: one of its tests (a child process) is slow, the fast subset leaves it out
    paths = ("tests/test_checkpoints.py",)
    suite_time.main(suite_time.Config(full=True, output=str(tmp_path / "times"), paths=paths))
    with open(tmp_path / "times.json") as f:
        rows = json.load(f)["rows"]
    fast, whole = rows["fast subset"], rows["whole suite"]
    assert fast["passed"] > 0 and whole["passed"] == fast["passed"] + 1 and fast["skipped"] == whole["skipped"] == 0
    assert fast["seconds"] > 0 and whole["seconds"] > 0
    table = (tmp_path / "times.md").read_text()
    assert "`python benchmarks/suite_time.py --full --paths tests/test_checkpoints.py`" in table
    assert f"| fast subset | `make test-fast` (`pytest -n auto -m 'not slow'`) | {fast['passed']} |" in table
    assert f"| whole suite | `make test` (`pytest -n auto --dist loadgroup`) | {whole['passed']} |" in table


def test_the_flags_are_the_makefiles(tmp_path):
    makefile = tmp_path / "Makefile"
    makefile.write_text('test: $(STAMP)\n\t$(BIN)/python -m pytest -n 3\n\ntest-fast: x\n\t$(BIN)/python -m pytest -m "not slow"\n')
    assert suite_time.make_flags("test", str(makefile)) == ["-n", "3"]
    assert suite_time.make_flags("test-fast", str(makefile)) == ["-m", "not slow"]
    assert suite_time.make_flags("test") == ["-n", "auto", "--dist", "loadgroup"]
    assert suite_time.make_flags("test-fast") == ["-n", "auto", "-m", "not slow"]
