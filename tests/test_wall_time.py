"""benchmarks/wall_time.py on one tiny case against this very commit: it runs each variant to its end
and writes its table. Its seconds are benchmark output, never test assertions."""

import json
import os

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


def test_the_cold_compile_mode_runs_each_script_in_an_empty_cache_of_its_own_then_warm(tmp_path, monkeypatch):
    # the runs themselves, their compile and the compile seconds they print, are the tiny case's above;
    # here the cold mode's own part: a fresh cache folder a script, empty for its first run, kept for its second
    calls = []

    def run(package_root, script, flags, runs_dir, **environment):
        cache = environment["TORCHINDUCTOR_CACHE_DIR"]
        calls.append((script, flags, cache, os.path.exists(cache) and bool(os.listdir(cache))))
        os.makedirs(cache, exist_ok=True)
        open(os.path.join(cache, f"graph-{len(calls)}"), "w").close()  # what a compile leaves there
        return {"wall_s": 30.0 / len(calls), "sps": 100, "global_step": 200, "compile_s": 20.0 / len(calls)}

    monkeypatch.setattr(wall_time, "run", run)
    monkeypatch.setattr(wall_time, "COLD_CASES", ["ddqn:cartpole --total-timesteps 200", "ppo:cartpole"])
    output = str(tmp_path / "wall_time")
    rows = wall_time.main(wall_time.Config(cold_compile=True, output=output))
    assert [(script, flags) for script, flags, _, _ in calls] == [
        ("ddqn", ["cartpole", "--total-timesteps", "200"])] * 2 + [("ppo", ["cartpole"])] * 2
    caches = [cache for _, _, cache, _ in calls]
    assert caches[0] == caches[1] != caches[2] == caches[3] and not caches[0].startswith(str(tmp_path))
    assert [filled for *_, filled in calls] == [False, True, False, True]  # cold, then warm from the cold run's
    assert rows == [{"case": "ddqn:cartpole --total-timesteps 200", "cold_compile_s": 20.0, "cold_wall_s": 30.0,
                     "warm_compile_s": 10.0, "warm_wall_s": 15.0},
                    {"case": "ppo:cartpole", "cold_compile_s": 20.0 / 3, "cold_wall_s": 10.0, "warm_compile_s": 5.0,
                     "warm_wall_s": 7.5}]
    with open(output + "_cold.json") as f:
        assert json.load(f) == rows
    table = open(output + "_cold.md").read().splitlines()
    assert table[-2:] == ["| ddqn:cartpole --total-timesteps 200 | 20.0 | 30.0 | 10.0 | 15.0 |",
                          "| ppo:cartpole | 6.7 | 10.0 | 5.0 | 7.5 |"]


def test_a_run_that_fell_back_to_eager_is_refused_not_timed_as_compiled(tmp_path, monkeypatch):
    said = "cannot compile the gradient step (ImportError: cannot import name 'x'); training eager"
    monkeypatch.setattr(wall_time.subprocess, "run", lambda *a, **k: wall_time.subprocess.CompletedProcess(
        a[0], 0, stdout="", stderr=f"some line\n{said}\n"))
    with pytest.raises(RuntimeError, match=r"ddqn\.py cartpole did not compile: cannot compile the gradient step"):
        wall_time.run(wall_time.ROOT, "ddqn", ["cartpole"], str(tmp_path))
