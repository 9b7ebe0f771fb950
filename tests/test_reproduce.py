"""benchmarks/reproduce.py and benchmarks/plot.py on a tiny sweep: 2 presets x 2 seeds of a few
hundred steps each, on the local backend and on a local Ray instance; resuming, failures."""

import csv
import glob
import importlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import tyro

import common
import plot
import reproduce
from cleanrl_style.plumbing.checkpoints import read_checkpoint
from helpers import (ROOT, assert_curves_continue, command_line, assert_gone, default_sigint, descendants, processes, kill_after_first_checkpoint,
                     listening_addresses, write_returns)

TINY = ["ddqn:cartpole", "ddqn:cartpole-buffer-500"]
TINY_FLAGS = "--total-timesteps 300"

# the tests that start a Ray instance take turns under `make test` (--dist loadgroup): one at a time on the machine
RAY = pytest.param("ray", marks=pytest.mark.xdist_group("ray"))


def tiny_config(tmp_path, **changes) -> reproduce.Config:
    fields = dict(sweep="tiny", presets=TINY, seeds=2, workers=2, runs_root=str(tmp_path / "runs"), extra=TINY_FLAGS,
                  eval_episodes=2)
    return reproduce.Config(**{**fields, **changes})


def run_folders(config) -> dict[str, list[str]]:
    """{job folder: [its run folders]} of a sweep."""
    folders = {}
    for job_dir in glob.glob(os.path.join(config.runs_root, config.sweep, "*", "*", "seed-*")):
        folders[job_dir] = sorted(p for p in os.listdir(job_dir) if os.path.isdir(os.path.join(job_dir, p)))
    return folders


def test_the_default_sweep_is_every_report_preset_and_fast_adds_the_fast_ones():
    presets = reproduce.default_presets()
    assert "ddqn:cartpole" in presets and "ddqn:lunarlander-train-freq-12" in presets
    assert "ppo:lunarlander-actor-lr-3e-3" in presets and "ppo_continuous:bipedalwalker-update-30000" in presets
    assert not [p for p in presets if p.endswith("-fast") or p == "ppo:cartpole"]
    assert len(presets) == 8 + 5 + 5
    fast = set(reproduce.default_presets(fast=True)) - set(presets)
    assert fast == {"ddqn:cartpole-fast", "ddqn:lunarlander-fast", "ppo:lunarlander-fast",
                    "ppo_continuous:bipedalwalker-fast"}


def test_plan_gives_each_seed_its_folder_and_flags(tmp_path):
    jobs = reproduce.plan(tiny_config(tmp_path))
    assert [(job.preset, job.seed) for job in jobs] == [("cartpole", 1), ("cartpole", 2),
                                                        ("cartpole-buffer-500", 1), ("cartpole-buffer-500", 2)]
    assert jobs[1].job_dir == os.path.join(str(tmp_path / "runs"), "tiny", "ddqn", "cartpole", "seed-2")
    assert jobs[1].argv == ["cartpole", "--seed", "2", "--torch-threads", "1", "--eval-episodes", "2",
                            "--total-timesteps", "300"]
    # a study's finalists run on more of its own seeds, apart from the study's 1-5 (and the record's name follows)
    later = reproduce.plan(tiny_config(tmp_path, presets=["ddqn:cartpole"], first_seed=1004, records_root="r"))
    assert [job.seed for job in later] == [1004, 1005] and later[0].argv[1:3] == ["--seed", "1004"]
    assert later[1].job_dir.endswith(os.path.join("cartpole", "seed-1005")) and later[1].record.endswith("seed-1005.npz")


@pytest.mark.parametrize("changes, message", [
    (dict(presets=["ddqn:no-such-preset"]), "ddqn.py has no preset 'no-such-preset'"),
    (dict(presets=["dqn:cartpole"]), "is not script:preset"),
    (dict(seeds=0), "--seeds must be at least 1"),
    (dict(first_seed=-1), "--first-seed cannot be negative"),
    (dict(eval_episodes=-1), "--eval-episodes cannot be negative"),
    (dict(extra="--buffer-size 0"), "rejects --extra='--buffer-size 0'"),
])
def test_bad_sweeps_are_refused_before_any_run(tmp_path, changes, message):
    with pytest.raises(ValueError, match=message):
        reproduce.plan(tiny_config(tmp_path, **changes))
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.slow
def test_the_command_line_refuses_an_unknown_preset_in_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "reproduce.py"), "--presets", "ppo:lunarlander-k-99",
         "--runs-root", str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("reproduce.py: error: ppo.py has no preset 'lunarlander-k-99'")
    assert "Traceback" not in result.stderr


BAD_FOLDERS = [
    ("reproduce.py", ["--runs-root", "/proc/nope", "--presets", "ddqn:cartpole"], "--runs-root /proc/nope: cannot make"),
    ("reproduce.py", ["--runs-root", __file__, "--presets", "ddqn:cartpole"], f"--runs-root {__file__} is a file"),
    ("reproduce.py", ["--scripts-dir", "/nope"], "--scripts-dir /nope has no ddqn.py, ppo.py, ppo_continuous.py"),
    ("plot.py", ["--sweeps", "nope"], "no finished runs of nope"),
    ("claims.py", ["--sweeps", "nope"], "no finished runs of nope"),
    ("throughput.py", ["--quick", "--output", "/proc/x/y"], "--output's folder /proc/x: cannot make the folder"),
    ("update_cost.py", ["--quick", "--output", "/proc/x/y"], "--output's folder /proc/x: cannot make the folder"),
]


@pytest.mark.parametrize("program, argv, message", BAD_FOLDERS, ids=[f"{p} {' '.join(a)}" for p, a, _ in BAD_FOLDERS])
def test_the_benchmarks_refuse_bad_folders_in_one_line(tmp_path, monkeypatch, capsys, program, argv, message):
    # in this process, through the command line each program's __main__ parses (its main(tyro.cli(Config))); a
    # refusal from the shell, its exit status and its lone stderr line, is the unknown preset's test above
    monkeypatch.chdir(tmp_path)
    module = importlib.import_module(program.removesuffix(".py"))
    capsys.readouterr()
    threads = torch.get_num_threads()
    with pytest.raises(SystemExit) as exit_info:
        module.main(tyro.cli(module.Config, args=argv))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and err.startswith(f"{program}: error: ") and message in err, err
    assert torch.get_num_threads() == threads  # refused before it set anything up


def check_sweep_outputs(config, tmp_path):
    """Every run finished and marked; plot.py draws both figures and a table of the config's seeds each."""
    folders = run_folders(config)
    assert len(folders) == 2 * config.seeds and all(len(runs) == 1 for runs in folders.values())
    for job_dir, (run,) in folders.items():
        summary = json.load(open(os.path.join(job_dir, run, "completed.json")))
        assert summary["global_step"] == 300 and not summary["interrupted"] and len(summary["eval_returns"]) == 2
        assert glob.glob(os.path.join(job_dir, run, "events.out.tfevents.*"))
        assert os.path.getsize(os.path.join(job_dir, reproduce.LOG_FILE)) > 0
    output = str(tmp_path / "figures")
    written = plot.main(plot.Config(sweeps=[config.sweep], runs_root=config.runs_root, output=output))
    assert {os.path.basename(p) for p in written} == {"ddqn_cartpole.png", "ddqn_cartpole-buffer-500.png",
                                                      "aggregate_CartPole-v1.png", "table.md", "table.csv"}
    assert all(os.path.getsize(p) > 0 for p in written)
    rows = list(csv.DictReader(open(os.path.join(output, "table.csv"))))
    assert [(r["preset"], r["seeds"], r["steps"], r["seeds_evaluated"]) for r in rows] == [
        (preset, str(config.seeds), "300", str(config.seeds)) for preset in ("cartpole", "cartpole-buffer-500")]


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    """The tiny sweep run once to its end on the local backend, with its records, and its outcome: the tests
    that start from a finished sweep copy it (they share an xdist group, so one worker runs it once)."""
    root = tmp_path_factory.mktemp("finished-sweep")
    config = tiny_config(root, records_root=str(root / "records"))
    return root, reproduce.sweep(config, reproduce.plan(config))


def copy_of(finished_sweep, tmp_path) -> None:
    shutil.copytree(finished_sweep[0], tmp_path, dirs_exist_ok=True)


@pytest.mark.slow
@pytest.mark.xdist_group("finished-sweep")
def test_a_local_sweep_runs_resumes_and_plots(tmp_path, finished_sweep):
    _, outcome = finished_sweep
    assert len(outcome["ran"]) == 4 and not outcome["failed"] and not outcome["skipped"]
    copy_of(finished_sweep, tmp_path)
    config = tiny_config(tmp_path)  # without its records: a run folder alone says whether its run finished
    check_sweep_outputs(config, tmp_path)

    # an interrupted run leaves a run folder without completed.json: only that one runs again
    before = run_folders(config)
    interrupted = os.path.join(config.runs_root, "tiny", "ddqn", "cartpole", "seed-2")
    os.remove(os.path.join(interrupted, before[interrupted][0], "completed.json"))
    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert [job.name for job in outcome["ran"]] == ["ddqn:cartpole seed 2"] and len(outcome["skipped"]) == 3
    after = run_folders(config)
    assert {k: v for k, v in after.items() if k != interrupted} == {k: v for k, v in before.items() if k != interrupted}
    assert len(after[interrupted]) == 1  # the partial run was cleared, not kept beside the new one

    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert not outcome["ran"] and len(outcome["skipped"]) == 4


@pytest.mark.slow
@pytest.mark.xdist_group("finished-sweep")
def test_a_sweep_keeps_records_that_stand_for_its_runs_once_they_are_gone(tmp_path, finished_sweep):
    copy_of(finished_sweep, tmp_path)
    config = tiny_config(tmp_path, records_root=str(tmp_path / "records"))
    records = sorted(os.path.relpath(p, config.records_root) for p in glob.glob(f"{config.records_root}/**/*.npz",
                                                                                 recursive=True))
    assert records == sorted(f"tiny/ddqn/{preset}/seed-{seed}.npz" for preset in ("cartpole", "cartpole-buffer-500")
                             for seed in (1, 2))
    from_runs = common.load_sweep(config.runs_root, "tiny")
    table_from_runs = plot.table(from_runs, plot.Config(sweeps=["tiny"], runs_root=config.runs_root))

    shutil.rmtree(config.runs_root)  # as a fresh clone has it: the records alone
    from_records = common.load_sweep(config.runs_root, "tiny", config.records_root)
    assert from_records.keys() == from_runs.keys()
    for key, runs in from_runs.items():
        for run, record in zip(runs, from_records[key], strict=True):
            np.testing.assert_array_equal(record.returns, run.returns)
            np.testing.assert_array_equal(record.steps, run.steps)
            np.testing.assert_allclose(record.seconds, run.seconds, rtol=1e-6)
            assert record.summary == {k: v for k, v in run.summary.items() if k != "episode_seconds"}
    config_records = plot.Config(sweeps=["tiny"], runs_root=config.runs_root, records_root=config.records_root)
    assert plot.table(from_records, config_records) == table_from_runs
    # a run with its record is finished: the sweep runs nothing and makes no run folder
    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert not outcome["ran"] and len(outcome["skipped"]) == 4 and not glob.glob(f"{config.runs_root}/tiny/*/*/*/*/")


def test_a_finished_run_gets_its_record_and_a_run_folder_is_read_before_a_record(tmp_path):
    runs_root, records_root = str(tmp_path / "runs"), str(tmp_path / "records")
    write_returns(f"{runs_root}/hand/ddqn/cartpole/seed-1/run", np.arange(5.0), np.arange(1, 6) * 10,
                  episode_seconds=[0.5, 1.0, 1.5, 2.0, 2.5], eval_returns=[7.0])
    config = reproduce.Config(sweep="hand", presets=["ddqn:cartpole"], seeds=2, runs_root=runs_root,
                              records_root=records_root)
    first, second = reproduce.plan(config)
    # a finished run without a record (swept before --records-root) gets one; an unrun seed does not
    assert reproduce.finished(first) and not reproduce.finished(second)
    assert first.record == f"{records_root}/hand/ddqn/cartpole/seed-1.npz" and not os.path.exists(second.record)
    record = common.read_record(first.record)
    np.testing.assert_array_equal(record.returns, np.arange(5.0))
    np.testing.assert_array_equal(record.seconds, [0.5, 1.0, 1.5, 2.0, 2.5])
    assert record.summary == {"global_step": 50, "seconds": 12.5, "eval_returns": [7.0]}
    # seed 2 only as a record, seed 1 as both: the run folder is read for seed 1
    common.write_record(common.Run(np.full(3, 9.0), np.array([5, 10, 15]), np.zeros(3), {"seconds": 1.0}),
                        common.record_path(records_root, "hand", "ddqn", "cartpole", 2))
    common.write_record(common.Run(np.full(3, -1.0), np.array([5, 10, 15]), np.zeros(3), {}), first.record)
    runs = common.load_sweep(runs_root, "hand", records_root)[("ddqn", "cartpole")]
    assert [list(run.returns) for run in runs] == [[0.0, 1.0, 2.0, 3.0, 4.0], [9.0, 9.0, 9.0]]
    assert list(common.load_sweep(runs_root, "hand")) == [("ddqn", "cartpole")]  # no records_root: the folder only


def test_a_file_that_is_not_a_record_is_refused_without_running_it(tmp_path):
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, returns=np.array([object()], dtype=object), steps=np.zeros(1), seconds=np.zeros(1),
             summary=np.array("{}"))
    text = tmp_path / "text.npz"
    text.write_text("not a record")
    for path in (pickled, text, tmp_path / "missing.npz"):
        with pytest.raises(ValueError, match=rf"^{re.escape(str(path))} is not a run record \("):
            common.read_record(str(path))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", RAY])
def test_a_killed_sweeps_run_is_resumed_from_its_checkpoint_and_its_lock_taken_over(tmp_path, backend):
    config = tiny_config(tmp_path, presets=["ddqn:cartpole"], seeds=1, backend=backend,
                         extra="--total-timesteps 3000 --checkpoint-frequency 1000")
    (job,) = reproduce.plan(config)
    run_dir = kill_after_first_checkpoint("ddqn", job.argv, job.job_dir)  # as a killed sweep leaves it
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with open(os.path.join(job.job_dir, reproduce.LOCK_FILE), "w") as f:
        f.write(f"{dead.pid}\n")  # ... with its lock file; the kernel holds no lock on it once its sweep is dead
    outcome = reproduce.sweep(config, [job])
    assert [j.name for j in outcome["ran"]] == ["ddqn:cartpole seed 1"] and not outcome["failed"]
    assert not outcome["elsewhere"]  # the dead sweep's lock was taken over
    assert run_folders(config) == {job.job_dir: [os.path.basename(run_dir)]}
    with open(os.path.join(run_dir, "completed.json")) as f:
        summary = json.load(f)
    assert summary["global_step"] == 3000 and 1000 <= summary["resumed_at_step"] < 3000
    assert_curves_continue(run_dir, summary["episodes"])
    with open(os.path.join(job.job_dir, reproduce.LOG_FILE)) as f:
        assert f"resuming {run_dir if backend == 'local' else ''}" in f.read()


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_local_ray_instance_listens_on_loopback_only_and_runs_tasks_at_the_sweeps_priority(tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_worker_niceness", raising=False)
    backend = reproduce.RayBackend(tiny_config(tmp_path, backend="ray"))
    try:
        addresses = listening_addresses(descendants(os.getpid()) | {os.getpid()})
        task_niceness = backend.ray.get(backend.ray.remote(num_cpus=1)(lambda: os.nice(0)).remote())
    finally:
        backend.close()
    assert addresses and addresses <= {"127.0.0.1", "0" * 24 + "01000000"}, addresses  # IPv4's and IPv6's loopback
    assert task_niceness == os.nice(0)  # not Ray's own 15


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_ray_sweep_runs_the_same_jobs_and_returns_their_files(tmp_path):
    # one seed a preset: two tasks at once on the instance's two CPUs; a table over seeds is the local sweep's test
    config = tiny_config(tmp_path, backend="ray", seeds=1)
    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert len(outcome["ran"]) == 2 and not outcome["failed"]
    check_sweep_outputs(config, tmp_path)


@pytest.mark.slow
@pytest.mark.xdist_group("finished-sweep")
def test_a_failed_run_is_reported_with_its_log_and_runs_again(tmp_path, capsys, finished_sweep):
    # the finished sweep with its buffer-500 runs cut off (no completed.json), to run again with a broken script
    copy_of(finished_sweep, tmp_path)
    config = tiny_config(tmp_path)
    for job_dir, (run,) in run_folders(config).items():
        if "cartpole-buffer-500" in job_dir:
            os.remove(os.path.join(job_dir, run, "completed.json"))
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    source = open(os.path.join(reproduce.SCRIPTS_DIR, "ddqn.py")).read()
    broken = source.replace('def main(args: Args, preset: str = "") -> dict:\n', 'def main(args: Args, preset: str = "") -> dict:\n'
                            '    if args.buffer_size == 500:\n        raise RuntimeError("replay memory on fire")\n', 1)
    assert broken != source
    (scripts / "ddqn.py").write_text(broken)
    config = tiny_config(tmp_path, scripts_dir=str(scripts))
    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert not outcome["ran"] and len(outcome["skipped"]) == 2
    # listed in the sweep's order, whichever of the two parallel runs failed first
    assert [(job.name, code) for job, code, _ in outcome["failed"]] == [("ddqn:cartpole-buffer-500 seed 1", 1),
                                                                        ("ddqn:cartpole-buffer-500 seed 2", 1)]
    assert outcome["failed"][0][2][-1] == "RuntimeError: replay memory on fire"
    assert reproduce.print_outcome(outcome, config) == 1
    err = capsys.readouterr().err
    assert "FAILED ddqn:cartpole-buffer-500 seed 2 (exit code 1)" in err and "    RuntimeError: replay memory on fire" in err

    # fixed, the sweep runs the failed runs again and skips the finished ones
    shutil.copy(os.path.join(reproduce.SCRIPTS_DIR, "ddqn.py"), scripts / "ddqn.py")
    outcome = reproduce.sweep(config, reproduce.plan(config))
    assert [job.name for job in outcome["ran"]] == ["ddqn:cartpole-buffer-500 seed 1", "ddqn:cartpole-buffer-500 seed 2"]
    assert len(outcome["skipped"]) == 2 and not outcome["failed"]
    check_sweep_outputs(config, tmp_path)  # the runs that ran again are whole runs, one folder each


class LastFirstBackend:
    """Every job at once, each ending (and failing) in the reverse of the order it started."""

    def __init__(self, config):
        self.slots, self.started = 100, []

    def submit(self, job):
        self.started.append(job)
        return job

    def wait(self, pending, timeout):
        return [self.started.pop()]

    def result(self, future):
        return 1, 0.0

    def close(self, cancel=False):
        pass


def test_failures_are_listed_in_the_sweeps_order_not_the_order_they_ended(tmp_path):
    config = tiny_config(tmp_path)
    jobs = reproduce.plan(config)
    outcome = reproduce.sweep(config, jobs, make_backend=LastFirstBackend)
    assert [job for job, _, _ in outcome["failed"]] == jobs
    assert all(tail == ["(no log)"] for _, _, tail in outcome["failed"])


def test_plot_reads_returns_and_computes_the_final_mean_and_the_bands(tmp_path):
    sweep = tmp_path / "runs" / "hand"
    # seed 1: 150 episodes returning 0..149; seed 2: 120 episodes returning 10 each
    write_returns(str(sweep / "ddqn" / "cartpole" / "seed-1" / "run"), np.arange(150.0), np.arange(1, 151) * 10)
    write_returns(str(sweep / "ddqn" / "cartpole" / "seed-2" / "run"), np.full(120, 10.0), np.arange(1, 121) * 5)
    runs = common.load_sweep(str(tmp_path / "runs"), "hand")
    first, second = runs[("ddqn", "cartpole")]
    np.testing.assert_array_equal(first.returns, np.arange(150.0))
    np.testing.assert_array_equal(second.steps, np.arange(1, 121) * 5)
    assert common.final_return(first) == np.mean(np.arange(50.0, 150.0))  # the last 100 episodes
    assert common.final_return(second) == 10.0
    np.testing.assert_allclose(common.trailing_mean(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])

    grid, mean, std = plot.curve([first, second], "episode", smooth=1)
    assert len(grid) == 120 and grid[0] == 1  # up to the shorter seed
    np.testing.assert_allclose(mean, (np.arange(120.0) + 10) / 2)
    np.testing.assert_allclose(std, np.abs(np.arange(120.0) - 10) / 2)
    grid, mean, _ = plot.curve([first, second], "steps", smooth=1, points=5)
    assert grid[0] == 10 and grid[-1] == 600  # the later start, the earlier end
    np.testing.assert_allclose(mean, (np.interp(grid, first.steps, first.returns) + 10) / 2)

    # one seed of another preset at 500 from the start, episode k ending k seconds in: its first
    # full 100-episode window closes at 100 s
    write_returns(str(sweep / "ddqn" / "cartpole-fast" / "seed-1" / "run"), np.full(150, 500.0),
                  np.arange(1, 151) * 500, episode_seconds=np.arange(1.0, 151.0), sps=6000, best_recent_return=500.0)
    runs = common.load_sweep(str(tmp_path / "runs"), "hand")
    rows = plot.table(runs, plot.Config(sweeps=["hand"], runs_root=str(tmp_path / "runs")))
    assert rows == [{"script": "ddqn", "preset": "cartpole", "env_id": "CartPole-v1", "seeds": 2,
                     "final_return_mean": round((99.5 + 10) / 2, 1), "final_return_std": round((99.5 - 10) / 2, 1),
                     "final_returns_by_seed": "99.5 10.0", "best_means_by_seed": "",
                     # two seeds: their IQM is their mean, and a resample's is 10, 54.75 or 99.5
                     "final_return_iqm": 54.8, "iqm_low": 10.0, "iqm_high": 99.5, "p_improvement_over_best": "",
                     "eval_return_mean": "", "eval_return_std": "", "seeds_evaluated": 0, "eval_returns_by_seed": "",
                     "zoo": "", "steps": (1500 + 600) // 2, "episodes": 135, "wall_seconds": 12.5, "sps": "",
                     "solved_at": 475.0, "seeds_solved": 0, "seconds_to_solve": ""},
                    {"script": "ddqn", "preset": "cartpole-fast", "env_id": "CartPole-v1", "seeds": 1,
                     "final_return_mean": 500.0, "final_return_std": 0.0, "final_returns_by_seed": "500.0",
                     "best_means_by_seed": "500.0",
                     "final_return_iqm": 500.0, "iqm_low": 500.0,
                     "iqm_high": 500.0, "p_improvement_over_best": 1.0, "eval_return_mean": "", "eval_return_std": "",
                     "seeds_evaluated": 0, "eval_returns_by_seed": "", "zoo": "", "steps": 75000, "episodes": 150,
                     "wall_seconds": 12.5, "sps": 6000, "solved_at": 475.0, "seeds_solved": 1,
                     "seconds_to_solve": 100.0}]
    assert [plot.solved_text(row) for row in rows] == ["475: never (0/2 seeds)", "475: 100 s (1/1 seeds)"]


def test_a_variation_names_the_hyperparameter_it_changes(ddqn, ppo):
    assert plot.best_of("cartpole-buffer-500", list(ddqn.PRESETS)) == "cartpole"
    assert plot.best_of("cartpole", list(ddqn.PRESETS)) is None
    found = plot.changes(ddqn.PRESETS["cartpole-train-freq-10"].args, ddqn.PRESETS["cartpole"].args)
    assert plot.describe(found) == "train_frequency=10 (best: 4)"
    found = plot.changes(ppo.PRESETS["lunarlander-actor-lr-3e-3"].args, ppo.PRESETS["lunarlander"].args)
    assert plot.describe(found) == "actor_learning_rate=0.003 (best: 0.0003)"


def test_the_table_gives_iqm_intervals_the_chance_to_beat_the_best_and_evaluations(tmp_path):
    sweep = tmp_path / "runs" / "hand"
    for seed, final in enumerate([100.0, 200.0, 300.0, 400.0, 500.0], start=1):  # every episode returns `final`
        write_returns(str(sweep / "ddqn" / "cartpole" / f"seed-{seed}" / "run"), np.full(100, final),
                      np.arange(1, 101) * 10, sps=100, eval_returns=[final, final + 2.0])
    for seed, final in enumerate([150.0, 250.0], start=1):
        write_returns(str(sweep / "ddqn" / "cartpole-buffer-500" / f"seed-{seed}" / "run"), np.full(100, final),
                      np.arange(1, 101) * 10, sps=100)
    config = plot.Config(sweeps=["hand"], runs_root=str(tmp_path / "runs"), output=str(tmp_path / "out"))
    best, variation = plot.table(common.load_sweeps(config.runs_root, config.sweeps), config)
    assert best["final_return_iqm"] == 300.0  # the mean of 200, 300, 400
    assert 100.0 <= best["iqm_low"] < 300.0 < best["iqm_high"] <= 500.0 and best["p_improvement_over_best"] == ""
    assert best["eval_return_mean"] == 301.0 and best["seeds_evaluated"] == 5  # each seed's mean: final + 1
    assert best["eval_returns_by_seed"] == "101.0 201.0 301.0 401.0 501.0"
    # 150 beats 100 only, 250 beats 100 and 200: 3 of the 10 pairs
    assert variation["p_improvement_over_best"] == 0.3 and variation["eval_return_mean"] == ""
    assert variation["final_return_iqm"] == 200.0
    plot.write_table([best, variation], config.output)
    best_row, variation_row = open(os.path.join(config.output, "table.md")).read().splitlines()[2:]
    assert "| 301.0 +/- 141.4 (5 seeds) |" in best_row and "| not evaluated |" in variation_row


@pytest.mark.slow
def test_an_interrupted_sweep_stops_its_runs_keeps_their_logs_and_exits_130(tmp_path):
    runs_root = tmp_path / "runs"
    command = [sys.executable, os.path.join(ROOT, "benchmarks", "reproduce.py"), "--sweep", "long", "--presets",
               "ddqn:cartpole", "--seeds", "1", "--runs-root", str(runs_root),
               "--extra=--total-episodes 1000000 --total-timesteps 100000000"]
    # a session of its own: the SIGINT reaches the sweep alone, which must pass it to its runs
    sweep = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                             preexec_fn=default_sigint)
    job_dir = runs_root / "long" / "ddqn" / "cartpole" / "seed-1"
    log = job_dir / reproduce.LOG_FILE
    for _ in range(600):
        if log.exists() and "step " in log.read_text():
            break  # the run prints progress lines once it is in its training loop
        time.sleep(0.1)
    sweep.send_signal(signal.SIGINT)
    try:  # past the sweep's own bounded wait for its runs
        _, err = sweep.communicate(timeout=reproduce.TERM_WAIT_SECONDS + 60)
    except subprocess.TimeoutExpired as timeout:
        left = subprocess.run(["ps", "-o", "pid,ppid,stat,wchan:20,cmd", "-g", str(sweep.pid)], capture_output=True,
                              text=True).stdout
        sweep.kill()
        pytest.fail(f"the sweep did not end: {timeout.stdout!r} {timeout.stderr!r}; its processes:\n{left}")
    assert sweep.returncode == 130
    assert "interrupted: 1 running and 0 queued runs will run when the sweep runs again" in err
    (run,) = [p for p in job_dir.iterdir() if p.is_dir()]
    assert glob.glob(str(run / "events.out.tfevents.*")) and not (run / "completed.json").exists()
    assert "interrupted at step" in (job_dir / reproduce.LOG_FILE).read_text()


@pytest.mark.slow
def test_a_terminated_sweep_checkpoints_its_runs_exits_143_and_the_next_one_resumes_them(tmp_path):
    runs_root = tmp_path / "runs"

    def command(total: str) -> list[str]:
        return sweep_command(runs_root, "--sweep", "term", "--presets", "ddqn:cartpole", "--seeds", "1",
                             f"--extra=--total-timesteps {total} --checkpoint-frequency 1000000000")

    sweep = subprocess.Popen(command("100000000"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    job_dir = runs_root / "term" / "ddqn" / "cartpole" / "seed-1"
    log = job_dir / reproduce.LOG_FILE
    for _ in range(600):
        if log.exists() and "step " in log.read_text():
            break
        time.sleep(0.1)
    runs = {pid for pid in descendants(sweep.pid) if "ddqn.py" in command_line(pid)}
    sweep.send_signal(signal.SIGTERM)  # the sweep alone, as a scheduler's scancel or kubectl delete would
    _, err = sweep.communicate(timeout=reproduce.TERM_WAIT_SECONDS + 60)
    assert sweep.returncode == 143, err
    assert "terminated (SIGTERM): 1 running runs write their checkpoints (up to 120 s); they and 0 queued runs go on" in err
    assert_gone(runs)
    (run,) = [p for p in job_dir.iterdir() if p.is_dir()]
    stopped = re.search(r"terminated \(SIGTERM\) at step (\d+)", log.read_text())
    assert stopped and read_checkpoint(str(run), "ddqn.py")[0]["global_step"] == int(stopped.group(1))
    again = subprocess.run(command(str(int(stopped.group(1)) + 300)), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and outcome_counts(again.stdout)["ran"] == 1, again.stderr
    with open(run / "completed.json") as f:
        assert json.load(f)["resumed_at_step"] == int(stopped.group(1))


def test_the_time_left_comes_from_the_preset_then_the_script_then_any_run(tmp_path):
    jobs = reproduce.plan(tiny_config(tmp_path, presets=["ddqn:cartpole", "ppo:lunarlander", "ppo:cartpole"], seeds=1))
    display = reproduce.Display(3, 0, 2, {"ddqn:cartpole": [10.0], "ppo:lunarlander": [300.0, 340.0]})
    assert [display.estimate(job) for job in jobs] == [10.0, 320.0, 320.0]
    display = reproduce.Display(3, 0, 2, {"ddqn:cartpole": [10.0]})
    assert display.estimate(jobs[2]) == 10.0
    # 2 slots: (320 + 320 queued, 10 - 4 left of the one running for 4 s) shared by two
    display = reproduce.Display(3, 0, 2, {"ddqn:cartpole": [10.0], "ppo:lunarlander": [300.0, 340.0]})
    assert display.seconds_left(jobs[1:], {jobs[0]: 100.0}, now=104.0) == (6 + 320 + 320) / 2
    assert display.seconds_left(jobs[1:], {jobs[0]: 100.0}, now=150.0) == (0 + 320 + 320) / 2  # overdue: none left
    assert reproduce.Display(3, 0, 2, {}).seconds_left(jobs, {}) is None


# --- sweeps under faults: no orphan runs, one writer per job folder ------------------------------


def sweep_command(runs_root, *flags) -> list[str]:
    return [sys.executable, os.path.join(ROOT, "benchmarks", "reproduce.py"), "--runs-root", str(runs_root), *flags]


def wait_for_runs(sweep: subprocess.Popen, count: int, timeout: float = 120) -> set[int]:
    """The pids of the `count` runs a sweep has started (the scripts' processes, on the local backend
    from cleanrl_style/, on Ray from a task's scratch folder), once all are alive."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        runs = {pid for pid in descendants(sweep.pid) if re.search(r"(ddqn|ppo|ppo_continuous)\.py\0", command_line(pid))}
        if len(runs) >= count:
            return runs
        assert sweep.poll() is None, sweep.communicate()
        time.sleep(0.05)
    raise AssertionError(f"fewer than {count} runs started within {timeout} s")


# Ray ends a dead driver's tasks once its raylet notices (about 3 s here); its two agent processes
# find the raylet gone and exit about a minute later, and the test ends them sooner
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", RAY])
def test_a_killed_sweep_takes_its_runs_with_it(tmp_path, backend):
    long_runs = "--extra=--total-timesteps 100000000"
    sweep = subprocess.Popen(sweep_command(tmp_path, "--sweep", "killed", "--presets", "ddqn:cartpole", "ppo:cartpole",
                                           "--seeds", "1", "--workers", "2", "--backend", backend, long_runs),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    everything = set()
    try:
        runs = wait_for_runs(sweep, 2)
        everything = descendants(sweep.pid)  # with Ray: the local instance's processes too
        sweep.kill()  # SIGKILL: no handler runs, as after an out-of-memory kill
        sweep.wait()
        assert_gone(runs)
        agents = {pid for pid in everything if re.search(r"ray::(DashboardAgent|RuntimeEnvAgent)", command_line(pid))}
        assert_gone(everything - agents)
    finally:  # whatever failed, nothing of the sweep is left running
        for pid in (everything | descendants(sweep.pid) | {sweep.pid}) & set(processes()):
            os.kill(pid, signal.SIGKILL)
        sweep.wait()


def outcome_counts(stdout: str) -> dict[str, int]:
    """The counts of a sweep's last line: 'sweep 'x': 3 ran, 0 skipped (...), 1 running elsewhere, 0 failed; ...'."""
    line = [line for line in stdout.splitlines() if line.startswith("sweep '")][-1]
    return {name: int(number) for number, name in re.findall(r"(\d+) (ran|skipped|running elsewhere|failed)", line)}


@pytest.mark.slow
def test_two_sweeps_of_one_name_run_each_run_once(tmp_path):
    # each sweep locks every job it will run before its first run starts: how long a run lasts is not what decides
    command = sweep_command(tmp_path, "--sweep", "twice", "--presets", *TINY, "--seeds", "1", "--workers", "1",
                            f"--extra={TINY_FLAGS}")
    sweeps = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        results = [sweep.communicate(timeout=300) for sweep in sweeps]
    finally:  # a sweep that hangs is killed, and its runs with it
        for sweep in sweeps:
            sweep.kill()
            sweep.wait()
    assert [sweep.returncode for sweep in sweeps] == [0, 0], results
    counts = [outcome_counts(out) for out, _ in results]
    assert sum(c["ran"] for c in counts) == 2 and all(c["failed"] == 0 for c in counts), counts
    for c in counts:  # each sweep accounts for every run once: its own, another's in flight, or finished
        assert c["ran"] + c["skipped"] + c["running elsewhere"] == 2, counts
    config = tiny_config(tmp_path, sweep="twice", runs_root=str(tmp_path), seeds=1)
    assert all(len(runs) == 1 for runs in run_folders(config).values()) and len(run_folders(config)) == 2
    for job_dir in run_folders(config):
        assert open(os.path.join(job_dir, reproduce.LOG_FILE)).read().count("run folder: ") == 1


def test_a_job_whose_lock_is_held_is_running_elsewhere(tmp_path):
    config = tiny_config(tmp_path, presets=["ddqn:cartpole"], seeds=1)
    (job,) = reproduce.plan(config)
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'w'); "
                               "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
                               os.path.join(job.job_dir, reproduce.LOCK_FILE)], stdout=subprocess.PIPE, text=True)
    try:
        os.makedirs(job.job_dir, exist_ok=True)
        assert holder.stdout.readline() == "held\n"
        outcome = reproduce.sweep(config, [job])
        assert outcome["elsewhere"] == [job] and not outcome["ran"] and not outcome["failed"]
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.slow
def test_screenshots_need_a_browser_and_a_finished_sweep(tmp_path):
    for argv, message in [(["--browser", "no-such-browser"], "no 'no-such-browser' on the PATH"),
                          (["--browser", "sh", "--sweep", "none", "--runs-root", str(tmp_path)], "no finished runs of none")]:
        result = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "screenshots.py"), *argv],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and result.stderr == f"screenshots.py: error: {message}" + (
            " (Debian: apt-get install chromium)\n" if "PATH" in message else f" under {tmp_path}\n"), result.stderr
