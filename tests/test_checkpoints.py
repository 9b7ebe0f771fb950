"""Tests of cleanrl_style/plumbing/checkpoints.py: checkpoints written atomically and read back,
the one before kept, truncated and tampered files, the flags a resume may change, random
streams, the stop on divergence, saved models and running statistics."""

import errno
import os
import random
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn as nn
from gymnasium.wrappers.utils import RunningMeanStd

from cleanrl_style.plumbing import checkpoints
from cleanrl_style.plumbing.checkpoints import CheckpointError
from helpers import ROOT, RunsCode


def state(step: int) -> dict:
    return {"script": "ppo.py", "global_step": step, "weights": torch.arange(4.0) * step, "rng": {"a": [1, 2]}}


def test_a_checkpoint_round_trips_and_keeps_the_one_before(tmp_path):
    path = checkpoints.write_checkpoint(str(tmp_path), state(1))
    assert path == str(tmp_path / "checkpoint.pt") and sorted(os.listdir(tmp_path)) == ["checkpoint.pt"]
    checkpoints.write_checkpoint(str(tmp_path), state(2))
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", "checkpoint.pt.previous"]  # no partial file left
    read, used = checkpoints.read_checkpoint(str(tmp_path), "ppo.py")
    assert used == path and read["global_step"] == 2 and read["rng"] == {"a": [1, 2]}
    torch.testing.assert_close(read["weights"], torch.arange(4.0) * 2)
    assert checkpoints.read_file(path + ".previous")["global_step"] == 1


def test_a_truncated_checkpoint_falls_back_to_the_one_before_in_one_line(tmp_path, capsys):
    checkpoints.write_checkpoint(str(tmp_path), state(1))
    path = checkpoints.write_checkpoint(str(tmp_path), state(2))
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    read, used = checkpoints.read_checkpoint(str(tmp_path), "ppo.py")
    assert used == path + ".previous" and read["global_step"] == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"ppo.py: {path} cannot be read (") and line.endswith("; using the checkpoint before it")
    with open(path + ".previous", "r+b") as f:
        f.truncate(10)
    with pytest.raises(CheckpointError, match="cannot be read .*, and there is no checkpoint before it"):
        checkpoints.read_checkpoint(str(tmp_path), "ppo.py")


def test_a_tampered_file_is_refused_without_running_its_code(tmp_path):
    marker = tmp_path / "code-ran"
    torch.save({"script": "ppo.py", "payload": RunsCode(str(marker))}, tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="cannot be read"):
        checkpoints.read_checkpoint(str(tmp_path), "ppo.py")
    assert not marker.exists()


def test_a_missing_folder_checkpoint_or_another_scripts_checkpoint_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="no such run folder"):
        checkpoints.read_checkpoint(str(tmp_path / "nope"), "ppo.py")
    with pytest.raises(CheckpointError, match="the run folder has no checkpoint.pt"):
        checkpoints.read_checkpoint(str(tmp_path), "ppo.py")
    checkpoints.write_checkpoint(str(tmp_path), state(1))
    with pytest.raises(CheckpointError, match="is not a checkpoint of ddqn.py"):
        checkpoints.read_checkpoint(str(tmp_path), "ddqn.py")
    with pytest.raises(CheckpointError, match="does not exist"):
        checkpoints.read_file(str(tmp_path / "nope.pt"))


def test_a_checkpoint_of_another_format_is_refused_naming_both(tmp_path):
    path = checkpoints.write_checkpoint(str(tmp_path), state(1))
    assert checkpoints.read_file(path)["format"] == checkpoints.CHECKPOINT_FORMAT == 2
    for written, age in ((None, "an older"), (1, "an older"), (3, "a newer"), ("2", "another")):
        saved = {**state(1), **({} if written is None else {"format": written})}
        torch.save(saved, path)
        with pytest.raises(CheckpointError) as refusal:
            checkpoints.read_checkpoint(str(tmp_path), "ppo.py")
        assert str(refusal.value) == (f"{path} was written by {age} version of ppo.py (checkpoint format "
                                      f"{written or 1}, this one reads 2) and cannot be resumed; start the run again")


@dataclass
class StepArgs:
    """An Args without an episode budget, as PPO's."""

    seed: int = 1
    total_timesteps: int = 100
    learning_rate: float = 0.1
    runs_dir: str = "runs"


def test_a_resume_may_change_the_budgets_and_outputs_only():
    saved = {"seed": 1, "total_timesteps": 100, "learning_rate": 0.1, "runs_dir": "runs"}
    args = StepArgs(total_timesteps=500, runs_dir="elsewhere")
    assert checkpoints.resumed_args(args, saved) is args
    with pytest.raises(ValueError) as error:
        checkpoints.resumed_args(StepArgs(learning_rate=0.5), saved)
    # the refusal lists the flags that may change, of those these Args have: no --total-episodes
    assert str(error.value) == ("--learning-rate is 0.5 but the checkpoint's run has 0.1; a resumed run keeps its "
                                "flags except --total-timesteps, --runs-dir")
    assert checkpoints.as_flag("total_timesteps") == "--total-timesteps"


def test_random_streams_round_trip_as_plain_values():
    generator = np.random.default_rng(5)
    random.seed(1)
    torch.manual_seed(2)
    generator.random(3)
    saved = checkpoints.random_streams({"minibatch": generator})
    expected = (random.random(), torch.rand(2), generator.random(2))
    random.seed(9)
    torch.manual_seed(9)
    other = np.random.default_rng(9)
    checkpoints.restore_random_streams(saved, {"minibatch": other})
    again = (random.random(), torch.rand(2), other.random(2))
    assert again[0] == expected[0]
    torch.testing.assert_close(again[1], expected[1])
    np.testing.assert_array_equal(again[2], expected[2])


def test_a_loss_or_weight_that_is_not_finite_stops_the_run_naming_the_checkpoint():
    network = nn.Linear(2, 1)
    checkpoints.check_finite({"loss": 1.0}, network, 10, None)  # finite: nothing happens
    with pytest.raises(checkpoints.Diverged) as error:
        checkpoints.check_finite({"loss": float("nan")}, network, 10, "RUN/checkpoint.pt")
    assert str(error.value) == "diverged at step 10 (loss nan); the last good checkpoint is RUN/checkpoint.pt"
    with torch.no_grad():
        network.weight[0, 0] = float("inf")
    with pytest.raises(checkpoints.Diverged) as error:
        checkpoints.check_finite({}, network, 20, None)
    assert str(error.value) == ("diverged at step 20 (a weight that is not finite); the last good checkpoint is "
                                "none (see --checkpoint-frequency)")


def test_a_saved_model_is_read_for_its_script_and_env_only(tmp_path):
    network = nn.Linear(3, 2)
    path = str(tmp_path / "m.cleanrl_model")
    checkpoints.save_model(path, "ppo.py", "CartPole-v1", hidden_size=8, agent=network.state_dict())
    saved = checkpoints.read_model(path, "ppo.py", "CartPole-v1", "agent")
    assert saved["hidden_size"] == 8 and saved["script"] == "ppo.py"
    loaded = checkpoints.load_weights(nn.Linear(3, 2), saved["agent"], path)
    torch.testing.assert_close(loaded.weight, network.weight)
    with pytest.raises(CheckpointError, match="not a model saved by ddqn.py --save-model"):
        checkpoints.read_model(path, "ddqn.py", "CartPole-v1", "q_network")
    with pytest.raises(CheckpointError, match="trained on CartPole-v1, not LunarLander-v3 .pass its preset or --env-id"):
        checkpoints.read_model(path, "ppo.py", "LunarLander-v3", "agent")
    with pytest.raises(CheckpointError, match="its weights do not fit the network"):
        checkpoints.load_weights(nn.Linear(4, 2), saved["agent"], path)


def test_running_statistics_round_trip_through_a_model_and_a_report():
    rms = RunningMeanStd(shape=(2,))
    rms.update(np.array([[1.0, 2.0], [3.0, 6.0]]))
    saved = checkpoints.saved_statistics(rms)
    assert isinstance(saved["mean"], torch.Tensor) and saved["count"] == rms.count
    for values, prefix in [(saved, ""), (checkpoints.statistics_values(rms, "obs_"), "obs_")]:
        again = checkpoints.running_statistics(values, prefix)
        np.testing.assert_array_equal(again.mean, rms.mean)
        np.testing.assert_array_equal(again.var, rms.var)
        assert again.count == rms.count
    assert checkpoints.saved_statistics(None) is None and checkpoints.running_statistics(None) is None
    assert checkpoints.statistics_values(None, "obs_") == {"obs_mean": None, "obs_var": None, "obs_count": None}
    assert checkpoints.running_statistics(checkpoints.statistics_values(None, "obs_"), "obs_") is None


@pytest.mark.slow
def test_a_write_that_fails_removes_its_partial_file_and_keeps_the_checkpoint_before(tmp_path):
    checkpoints.write_checkpoint(str(tmp_path), state(1))
    # a child process whose files may not grow past 4 KiB: the write fails as on a full disk
    code = ("import errno, resource, signal, sys, torch; from cleanrl_style.plumbing import checkpoints; "
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN); resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))\n"
            "try: checkpoints.write_checkpoint(sys.argv[1], {'script': 'ppo.py', 'global_step': 2, "
            "'weights': torch.zeros(10000)})\nexcept OSError as error: sys.exit(error.errno)")
    child = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert child.returncode == errno.EFBIG, child.stderr
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt"]
    assert checkpoints.read_checkpoint(str(tmp_path), "ppo.py")[0]["global_step"] == 1


def test_load_model_takes_a_model_a_checkpoint_or_a_run_folder(tmp_path):
    network = nn.Linear(3, 2)
    saved = checkpoints.model("ppo.py", "CartPole-v1", hidden_size=8, agent=network.state_dict())
    run_dir = str(tmp_path / "run")
    os.makedirs(run_dir)
    with pytest.raises(CheckpointError, match=r"the run folder has no saved model \(\*\.cleanrl_model\) and no checkpoint\.pt"):
        checkpoints.read_model(run_dir, "ppo.py", "CartPole-v1", "agent")
    path = checkpoints.write_checkpoint(run_dir, {"script": "ppo.py", "args": {}, "global_step": 7, "model": saved})
    for given in (path, run_dir):  # an unfinished run: its checkpoint's model
        read = checkpoints.read_model(given, "ppo.py", "CartPole-v1", "agent")
        assert read["hidden_size"] == 8 and read["script"] == "ppo.py"
        torch.testing.assert_close(read["agent"]["weight"], network.weight)
    checkpoints.save_model(os.path.join(run_dir, "ppo.cleanrl_model"), "ppo.py", "CartPole-v1", hidden_size=16,
                           agent=network.state_dict())
    assert checkpoints.read_model(run_dir, "ppo.py", "CartPole-v1", "agent")["hidden_size"] == 16  # the saved model first
    with pytest.raises(CheckpointError, match="not a model saved by ddqn.py --save-model, nor one of its checkpoints"):
        checkpoints.read_model(path, "ddqn.py", "CartPole-v1", "q_network")
    old = checkpoints.write_checkpoint(str(tmp_path), {"script": "ppo.py", "args": {}, "global_step": 3})
    with pytest.raises(CheckpointError, match="a checkpoint written before checkpoints held their model"):
        checkpoints.read_model(old, "ppo.py", "CartPole-v1", "agent")
