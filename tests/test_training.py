"""Tests of cleanrl_style/plumbing/training.py on a loop of its own: a run's folder and seeds, its
checkpoints and their cadence, the stops that end its loop, its end (the saved model, the
summary, completed.json) and what the process prints and exits with."""

import errno
import json
import os
import random
import signal
import time
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn as nn

from cleanrl_style.plumbing import training
from cleanrl_style.plumbing.checkpoints import Diverged, read_checkpoint, read_file
from cleanrl_style.plumbing.cli import RunFlags
from cleanrl_style.plumbing.processes import WorkerFailed
from helpers import read_events


@dataclass
class Args(RunFlags):
    env_id: str = "CartPole-v1"
    num_envs: int = 2
    total_timesteps: int = 100
    max_episode_steps: int = 20


@dataclass
class EpisodeArgs(Args):
    total_episodes: int = 10


def start(tmp_path, **fields) -> training.Training:
    fields = {"runs_dir": str(tmp_path), "exp_name": "toy", **fields}
    return training.Training.start("toy.py", (EpisodeArgs if "total_episodes" in fields else Args)(**fields), preset="small")


def test_a_run_makes_its_folder_and_seeds_everything(tmp_path):
    run = start(tmp_path, seed=4)
    draws = (random.random(), np.random.random(), torch.rand(1).item())
    again = start(tmp_path / "again", seed=4)
    assert (random.random(), np.random.random(), torch.rand(1).item()) == draws
    assert os.path.basename(run.dir).startswith("CartPole-v1__toy__4__") and run.device.type == "cpu"
    assert os.path.dirname(run.dir) == str(tmp_path) and os.path.isdir(run.dir)  # under --runs-dir
    assert torch.get_num_threads() == 1 and not run.log.counts_episodes
    run.writer.close()
    again.writer.close()
    assert "hyperparameters/text_summary" in read_events(run.dir).Tags()["tensors"]


def test_making_a_run_changes_nothing_outside_it_until_it_starts(tmp_path):
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    torch.set_num_threads(2)
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)

    def streams():
        return random.getstate(), np.random.get_state()[1].tolist(), torch.get_rng_state().tolist()

    before = streams()
    run = training.Training("toy.py", Args(runs_dir=str(tmp_path), exp_name="toy", seed=4))
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers
    assert torch.get_num_threads() == 2 and streams() == before  # not reseeded
    run.writer.close()
    started = training.Training.start("toy.py", Args(runs_dir=str(tmp_path / "b"), exp_name="toy", seed=4))
    assert signal.getsignal(signal.SIGTERM) == started.stops.ask_to_terminate and torch.get_num_threads() == 1
    assert streams() != before and random.getstate() == (random.seed(4), random.getstate())[1]  # seeded with --seed
    started.end_training(0)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers
    started.writer.close()


def test_checkpoints_fall_due_every_so_many_steps_and_at_the_end(tmp_path):
    run = start(tmp_path, checkpoint_frequency=10)
    assert [run.checkpoint_due(a, b, at_end=False) for a, b in [(0, 9), (9, 10), (10, 19), (15, 35)]] == \
        [False, True, False, True]
    assert run.checkpoint_due(3, 4, at_end=True)
    assert not start(tmp_path / "none", checkpoint_frequency=0).checkpoint_due(0, 100, at_end=True)


def test_a_checkpoint_holds_the_run_and_a_resume_restores_it(tmp_path):
    run = start(tmp_path, checkpoint_frequency=10)
    network, generator = nn.Linear(2, 1), np.random.default_rng(3)
    run.episodes.record(5.0, 3, 8, 0.0)
    run.checkpoint(12, network=network.state_dict(), updates=2, random_streams={"python": random.getstate(),
                   "torch": torch.get_rng_state(), "minibatch": generator.bit_generator.state})
    state, _ = read_checkpoint(run.dir, "toy.py")
    assert (state["global_step"], state["updates"], state["args"]["checkpoint_frequency"]) == (12, 2, 10)
    assert state["episodes"]["returns"] == [5.0] and run.checkpoint_path == os.path.join(run.dir, "checkpoint.pt")
    expected = generator.random()
    resumed = training.Training.start("toy.py", Args(runs_dir=str(tmp_path), exp_name="toy", checkpoint_frequency=10,
                                               total_timesteps=200, resume=run.dir))
    assert resumed.dir == run.dir and resumed.restored["global_step"] == 12 and resumed.episodes.returns == [5.0]
    other, again = nn.Linear(2, 1), np.random.default_rng(99)
    resumed.restore({"minibatch": again}, network=other)
    torch.testing.assert_close(other.weight, network.weight)
    assert again.random() == expected


@pytest.mark.parametrize("error, stopped_by, failure, line", [
    (KeyboardInterrupt(), training.Stop.INTERRUPTED, None, "interrupted at step 30; closing the run"),
    (WorkerFailed("the collector process died (exit code -9)"), training.Stop.FAILED,
     "the collector process died (exit code -9)", "the collector process died (exit code -9); stopping the run at step 30"),
    (Diverged("diverged at step 30 (loss nan)"), training.Stop.DIVERGED, "diverged at step 30 (loss nan)",
     "diverged at step 30 (loss nan); stopping the run at step 30"),
], ids=["ctrl-c", "collector", "divergence"])
def test_each_stop_ends_the_loop_in_one_line(tmp_path, capsys, error, stopped_by, failure, line):
    run = start(tmp_path)
    assert isinstance(error, training.STOPS) and run.stops.stopped_by is training.Stop.NONE and not run.stopped
    run.stop(error, 30)
    assert (run.stops.stopped_by, run.stops.failure, run.stopped) == (stopped_by, failure, True)
    assert (run.interrupted, run.stops.diverged, run.stops.terminated) == (stopped_by is training.Stop.INTERRUPTED,
                                                               stopped_by is training.Stop.DIVERGED, False)
    assert capsys.readouterr().err.strip() == line
    run.writer.close()


def test_a_failed_write_after_a_stop_keeps_the_stop_and_adds_the_failure(tmp_path, capsys):
    run = start(tmp_path)
    run.stop(KeyboardInterrupt(), 5)
    run.write_failed(5, OSError(28, "No space left on device"))
    assert run.stops.stopped_by is training.Stop.INTERRUPTED and run.stops.failure.startswith("cannot write the run folder")
    fresh = start(tmp_path / "fresh")
    fresh.write_failed(3, OSError(28, "No space left on device"))
    assert fresh.stops.stopped_by is training.Stop.FAILED and fresh.stopped
    run.writer.close(), fresh.writer.close()


def test_a_run_can_finish_before_its_end_was_recorded(tmp_path):
    # every attribute finish reads is set from the start: no AttributeError before end_training
    run = start(tmp_path)
    summary = run.finish(None, {})
    assert (summary["global_step"], summary["sps"], summary["model_path"]) == (0, 0, None)


def test_a_run_counting_episodes_names_the_episode_where_it_stops(tmp_path, capsys):
    run = start(tmp_path, total_episodes=10)
    run.episodes.record(1.0, 1, 1, 0.0)
    run.stop(KeyboardInterrupt(), 7)
    assert run.log.counts_episodes and capsys.readouterr().err.strip() == "interrupted at step 7, episode 1; closing the run"
    run.writer.close()


def test_a_finished_run_saves_its_model_and_marks_its_folder(tmp_path):
    run = start(tmp_path, save_model=True)
    run.model_state = lambda: dict(hidden_size=8, agent={"w": torch.ones(2)})
    run.episodes.record(3.0, 2, 40, 0.0)
    path = run.end_training(100)
    summary = run.finish(None, {"agent": "the network"}, updates=5)
    assert path == os.path.join(run.dir, "toy.cleanrl_model") and read_file(path)["hidden_size"] == 8
    assert summary["objects"] == {"agent": "the network"} and summary["updates"] == 5
    with open(os.path.join(run.dir, "completed.json")) as f:
        assert json.load(f) == {key: value for key, value in summary.items() if key != "objects"}
    assert {"charts/SPS", "hparams/final_return", "hparams/sps"} <= set(read_events(run.dir).Tags()["scalars"])


def test_a_diverged_run_saves_no_model_and_is_not_marked_finished(tmp_path):
    run = start(tmp_path, save_model=True, eval_episodes=3)
    run.stop(Diverged("diverged at step 5"), 5)
    path = run.end_training(5)
    assert run.evaluate(lambda obs, rng: 0, "greedy") is None  # a stopped run is not evaluated
    summary = run.finish(None, {})
    assert not os.path.exists(path) and not os.path.exists(os.path.join(run.dir, "completed.json"))
    assert summary["failure"] == "diverged at step 5" and summary["model_path"] == path


@pytest.mark.parametrize("summary, status", [({"interrupted": False, "terminated": False, "failure": None}, 0),
                                             ({"interrupted": True, "terminated": False, "failure": None}, 130),
                                             ({"interrupted": False, "terminated": True, "failure": None}, 143),
                                             ({"interrupted": False, "terminated": False, "failure": "it broke"}, 1)])
def test_the_process_prints_its_run_and_exits_with_its_status(capsys, summary, status):
    summary = {"run_dir": "runs/R", "episodes": 3, "global_step": 40, "sps": 9, "mean_recent_return": 1.0,
               "best_recent_return": 2.0, "best_recent_return_episode": 2, "best_recent_return_step": 30, **summary}
    assert training.print_outcome(summary) == status
    out = capsys.readouterr().out
    assert out.startswith("run folder: runs/R\n") and "view it with: tensorboard --logdir runs" in out
    assert training.print_outcome({"run_dir": "runs/E", "returns": [1.0]}) == 0
    assert capsys.readouterr().out == f"returns written to {os.path.join('runs/E', 'eval.json')}\n"


def test_sigterm_makes_the_next_checkpoint_due_and_that_checkpoint_ends_the_loop(tmp_path, capsys):
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as in a script's process
    run = start(tmp_path, checkpoint_frequency=0)  # no checkpoints otherwise
    assert not run.checkpoint_due(0, 50, at_end=False)
    os.kill(os.getpid(), signal.SIGTERM)  # handled: the test process goes on
    assert run.stops.terminating and run.checkpoint_due(0, 1, at_end=False)
    run.model_state = lambda: dict(hidden_size=4, agent={"w": torch.zeros(2)})
    with pytest.raises(training.Terminated):
        run.checkpoint(37, updates=3)
    assert read_checkpoint(run.dir, "toy.py")[0]["global_step"] == 37
    run.stop(training.Terminated(), 37)
    assert capsys.readouterr().err.strip() == (f"terminated (SIGTERM) at step 37; the checkpoint is {run.checkpoint_path}; "
                                               f"resume with: python cleanrl_style/toy.py --resume {run.dir}")
    run.end_training(37)
    # the run's handler goes with the run; a second SIGTERM as the process exits is ignored: it ends with 143
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    signal.signal(signal.SIGTERM, before)
    summary = run.finish(None, {})
    assert summary["terminated"] and not os.path.exists(os.path.join(run.dir, "completed.json"))


def test_a_process_with_its_own_sigterm_handler_gets_it_back_after_a_terminated_run(tmp_path):
    def own(signum, frame):
        pass

    before = signal.signal(signal.SIGTERM, own)
    try:
        run = start(tmp_path, checkpoint_frequency=0)
        os.kill(os.getpid(), signal.SIGTERM)
        assert run.stops.terminating
        run.end_training(3)
        assert signal.getsignal(signal.SIGTERM) is own
    finally:
        signal.signal(signal.SIGTERM, before)


def test_a_ctrl_c_that_library_code_swallowed_ends_the_loop_at_the_next_checkpoint_due(tmp_path):
    # Python's own Ctrl-C handler, which a run takes over (one that ignores Ctrl-C, it leaves alone):
    # a test that ran before in this process may have left another
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    run = start(tmp_path, checkpoint_frequency=0)
    assert signal.getsignal(signal.SIGINT) == run.stops.ask_to_interrupt
    assert not run.checkpoint_due(0, 50, at_end=False)
    try:  # as torch's C++ code does with an exception raised in the Python it calls
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1)  # the handler runs here, in the main thread
    except KeyboardInterrupt:
        pass
    else:
        pytest.fail("Ctrl-C raised no KeyboardInterrupt")
    with pytest.raises(KeyboardInterrupt):
        run.checkpoint_due(50, 51, at_end=False)
    run.end_training(51)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the run's handler goes with the run
    signal.signal(signal.SIGINT, before)


def test_pause_at_step_makes_a_checkpoint_due_there_that_ends_the_loop_as_sigterm_does(tmp_path, capsys):
    run = start(tmp_path, checkpoint_frequency=0, pause_at_step=40)
    assert not run.checkpoint_due(0, 39, at_end=False)
    assert not run.checkpoint_due(39, 44, at_end=True) and not run.stops.terminating  # the budget ends there: it finishes
    assert run.checkpoint_due(39, 44, at_end=False) and run.stops.terminating
    run.model_state = lambda: dict(hidden_size=4, agent={"w": torch.zeros(2)})
    with pytest.raises(training.Terminated):
        run.checkpoint(44, updates=3)
    run.stop(training.Terminated(), 44)
    assert capsys.readouterr().err.strip() == (f"paused (--pause-at-step) at step 44; the checkpoint is "
                                               f"{run.checkpoint_path}; resume with: python cleanrl_style/toy.py "
                                               f"--resume {run.dir}")
    run.end_training(44)
    assert run.finish(None, {})["terminated"] and not os.path.exists(os.path.join(run.dir, "completed.json"))


def test_a_second_sigterm_during_the_checkpoint_leaves_it_whole(tmp_path, monkeypatch):
    run = start(tmp_path, checkpoint_frequency=10)
    write = training.write_checkpoint

    def signalled_write(run_dir, state):
        os.kill(os.getpid(), signal.SIGTERM)
        return write(run_dir, state)

    os.kill(os.getpid(), signal.SIGTERM)
    monkeypatch.setattr(training, "write_checkpoint", signalled_write)
    with pytest.raises(training.Terminated):
        run.checkpoint(12, network=nn.Linear(2, 1).state_dict())
    state, used = read_checkpoint(run.dir, "toy.py")
    assert state["global_step"] == 12 and used == run.checkpoint_path and run.checkpoint_seconds
    run.end_training(12)
    run.writer.close()


def test_a_checkpoint_that_cannot_be_written_names_the_one_kept(tmp_path, monkeypatch):
    run = start(tmp_path, checkpoint_frequency=10)

    def full_disk(run_dir, state):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(training, "write_checkpoint", full_disk)
    with pytest.raises(training.WriteFailed, match=r"^cannot write a checkpoint at step 10 \(No space left on device\); "
                                                   r"no checkpoint was written$"):
        run.checkpoint(10)
    monkeypatch.undo()
    run.checkpoint(20)
    monkeypatch.setattr(training, "write_checkpoint", full_disk)
    with pytest.raises(training.WriteFailed) as failed:
        run.checkpoint(30)
    assert str(failed.value).endswith(f"; the last checkpoint, {run.checkpoint_path}, is kept")
    assert read_checkpoint(run.dir, "toy.py")[0]["global_step"] == 20
    run.writer.close()


def test_an_unwritable_run_folder_is_a_failure_and_any_other_os_error_is_raised(tmp_path, capsys, monkeypatch):
    run = start(tmp_path, save_model=True)
    run.stop(OSError(errno.EDQUOT, os.strerror(errno.EDQUOT)), 8)
    assert run.stops.failure == "cannot write the run folder at step 8 (Disk quota exceeded); no checkpoint was written"
    assert capsys.readouterr().err.strip() == run.stops.failure
    other = start(tmp_path / "other")
    with pytest.raises(FileNotFoundError):
        other.stop(FileNotFoundError(errno.ENOENT, "No such file or directory"), 8)
    other.writer.close()

    def failing_save(*args, **kwargs):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    again = start(tmp_path / "again", save_model=True)
    monkeypatch.setattr(training, "save_model", failing_save)
    again.end_training(9)  # the model cannot be written: one line, no traceback
    assert again.stops.failure.startswith("cannot write the run folder at step 9 (Input/output error)")
    assert again.finish(None, {})["failure"] == again.stops.failure
    assert not os.path.exists(os.path.join(again.dir, "completed.json"))
    run.writer.close()
