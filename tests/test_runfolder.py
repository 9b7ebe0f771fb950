"""Tests of cleanrl_style/plumbing/runfolder.py: the run folder's name, the summary, completed.json
and the reader the benchmarks use, on hand-built runs."""

import glob
import json
import os
from dataclasses import dataclass

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import runfolder
from cleanrl_style.plumbing.episodes import Episodes


@dataclass
class Names:
    runs_dir: str
    env_id: str = "CartPole-v1"
    exp_name: str = "ddqn-cartpole"
    seed: int = 3


def test_a_run_folder_is_named_as_cleanrl_names_its_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(runfolder.time, "time", lambda: 1700000000.7)
    assert runfolder.new_run_dir(Names(str(tmp_path))) == str(tmp_path / "CartPole-v1__ddqn-cartpole__3__1700000000")
    assert runfolder.new_run_dir(Names("runs"), "-eval") == os.path.join("runs", "CartPole-v1__ddqn-cartpole-eval__3__1700000000")
    assert runfolder.model_path("RUN", "ppo-cartpole") == os.path.join("RUN", "ppo-cartpole.cleanrl_model")


def test_best_recent_mean_finds_the_first_best_window():
    assert runfolder.best_recent_mean([0.0, 10.0, 20.0, 30.0, 0.0], window=3) == (20.0, 4)  # 10, 20, 30
    assert runfolder.best_recent_mean([5.0, 1.0, 5.0, 1.0, 5.0], window=2) == (3.0, 2)  # ties: the first window
    assert runfolder.best_recent_mean([500.0] * 3 + [9.0] * 5, window=3) == (500.0, 3)  # held, then forgotten
    assert runfolder.best_recent_mean([1.0, 4.0], window=100) == (2.5, 2)  # fewer than a window: all of them
    mean, episode = runfolder.best_recent_mean([], window=100)
    assert np.isnan(mean) and episode == 0


def test_the_summary_holds_the_episodes_and_the_best_window(tmp_path):
    writer = SummaryWriter(str(tmp_path))
    episodes = Episodes(1, writer, start_time=0.0)
    for ret, step in [(1.0, 10), (5.0, 20), (3.0, 35)]:
        episodes.record(ret, 7, step, ended_at=step / 10)
    writer.close()
    summary = runfolder.run_summary("RUN", episodes, 40, sps=123, seconds=4.5, updates=2)
    assert summary == {"run_dir": "RUN", "global_step": 40, "episodes": 3, "episode_returns": [1.0, 5.0, 3.0],
                       "episode_seconds": [1.0, 2.0, 3.5], "episode_steps": [10, 20, 35], "mean_recent_return": 3.0,
                       "best_recent_return": 3.0, "best_recent_return_episode": 3, "best_recent_return_step": 35,
                       "sps": 123, "seconds": 4.5, "updates": 2}


def test_completed_json_is_written_whole_and_read_back(tmp_path):
    assert runfolder.read_completed(str(tmp_path)) == {}  # a run that did not finish
    runfolder.mark_completed(str(tmp_path), {"global_step": 7, "returns": [1.5]})
    assert sorted(os.listdir(tmp_path)) == ["completed.json"]  # no partial file left beside it
    with open(tmp_path / "completed.json") as f:
        assert json.load(f) == {"global_step": 7, "returns": [1.5]}
    assert runfolder.read_completed(str(tmp_path)) == {"global_step": 7, "returns": [1.5]}


def write_run(run_dir, returns, steps, summary=None):
    writer = SummaryWriter(str(run_dir))
    for ret, step in zip(returns, steps):
        writer.add_scalar(runfolder.RETURN_TAG, ret, step)
    writer.close()
    if summary is not None:
        runfolder.mark_completed(str(run_dir), summary)


def test_the_reader_takes_the_returns_from_the_events_and_the_seconds_from_the_summary(tmp_path):
    write_run(tmp_path, [1.0, 2.0, 4.0], [10, 30, 60], {"episode_seconds": [0.5, 1.5, 3.0], "global_step": 60})
    run = runfolder.read_run(str(tmp_path))
    np.testing.assert_array_equal(run.returns, [1.0, 2.0, 4.0])
    np.testing.assert_array_equal(run.steps, [10, 30, 60])
    np.testing.assert_array_equal(run.seconds, [0.5, 1.5, 3.0])
    assert run.summary["global_step"] == 60


def event_seconds(run_dir) -> list[float]:
    """The returns' wall times from the file's first event, read from the raw records (not runfolder's reader)."""
    (path,) = glob.glob(os.path.join(str(run_dir), "events.out.tfevents.*"))
    events = list(EventFileLoader(path).Load())
    return [event.wall_time - events[0].wall_time for event in events
            if any(value.tag == runfolder.RETURN_TAG for value in event.summary.value)]


def test_without_a_summary_the_reader_takes_the_events_wall_times(tmp_path):
    write_run(tmp_path, [1.0, 2.0], [10, 30])
    run = runfolder.read_run(str(tmp_path))
    assert run.summary == {}
    np.testing.assert_allclose(run.seconds, event_seconds(tmp_path), atol=1e-6)
    empty = tmp_path / "empty"
    SummaryWriter(str(empty)).close()
    run = runfolder.read_run(str(empty))  # no episode: nothing to read
    assert run.returns.tolist() == run.steps.tolist() == run.seconds.tolist() == []


@pytest.mark.parametrize("seconds", [None, [1.0]], ids=["none", "fewer-than-the-episodes"])
def test_seconds_that_do_not_fit_the_episodes_are_not_used(tmp_path, seconds):
    write_run(tmp_path, [1.0, 2.0], [10, 30], {"episode_seconds": seconds})
    np.testing.assert_allclose(runfolder.read_run(str(tmp_path)).seconds, event_seconds(tmp_path), atol=1e-6)
