"""benchmarks/wall_time.py on one tiny case against this very commit: it runs each variant to its end
and writes its table. Its seconds are benchmark output, never test assertions."""

import json

import pytest

import wall_time


@pytest.mark.slow
@pytest.mark.usefixtures("compiled_processes")  # it times the compile
def test_a_tiny_case_runs_every_variant_and_writes_the_table(tmp_path):
    output = str(tmp_path / "wall_time")
    rows = wall_time.main(wall_time.Config(cases=["ddqn:cartpole --total-timesteps 200"], commit="HEAD",
                                           output=output))
    (row,) = rows
    assert row["steps"] == 200 and row["compile_s"] > 0  # the default run compiled, and said so
    assert all(row[f"{variant}_wall_s"] > 0 and row[f"{variant}_sps"] > 0 for variant in wall_time.VARIANTS)
    assert row["eager_rounds"][0]["compile_s"] == 0  # --no-compile compiles nothing
    with open(output + ".json") as f:
        assert json.load(f) == rows
    assert "| ddqn:cartpole --total-timesteps 200 | 200 |" in open(output + ".md").read()


@pytest.mark.slow
@pytest.mark.usefixtures("compiled_processes")
def test_the_cold_compile_mode_compiles_in_a_cache_of_its_own_then_warm(tmp_path, monkeypatch):
    monkeypatch.setattr(wall_time, "COLD_CASES", ["ddqn:cartpole --total-timesteps 200"])
    output = str(tmp_path / "wall_time")
    (row,) = wall_time.main(wall_time.Config(cold_compile=True, output=output))
    assert row["cold_compile_s"] > 0 and row["warm_compile_s"] > 0  # both runs compiled and said so
    assert "| ddqn:cartpole --total-timesteps 200 |" in open(output + "_cold.md").read()


def test_a_run_that_fell_back_to_eager_is_refused_not_timed_as_compiled(tmp_path, monkeypatch):
    said = "cannot compile the gradient step (ImportError: cannot import name 'x'); training eager"
    monkeypatch.setattr(wall_time.subprocess, "run", lambda *a, **k: wall_time.subprocess.CompletedProcess(
        a[0], 0, stdout="", stderr=f"some line\n{said}\n"))
    with pytest.raises(RuntimeError, match=r"ddqn\.py cartpole did not compile: cannot compile the gradient step"):
        wall_time.run(wall_time.ROOT, "ddqn", ["cartpole"], str(tmp_path))
