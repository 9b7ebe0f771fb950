"""Tests of cleanrl_style/plumbing/checks.py: each check's refusal on a hand-built Args, and what
passes."""

import importlib
import os
import sys
from dataclasses import dataclass

import gymnasium as gym
import pytest
import torch

from cleanrl_style.plumbing import checks
from cleanrl_style.plumbing.cli import RunFlags
from helpers import COUNTING_ENV_ID, assert_cli_error


@dataclass
class Args(RunFlags):
    env_id: str = "CartPole-v1"
    num_envs: int = 2
    vector_mode: str = "sync"
    batch_size: int = 8
    buffer_size: int = 16
    learning_rate: float = 0.1
    gamma: float = 0.9
    gae_lambda: float | None = None
    update_timesteps: int = 12


def refusal(check, **fields) -> str:
    with pytest.raises(ValueError) as error:
        check(Args(**fields))
    return str(error.value)


def test_each_bound_is_refused_naming_the_flag():
    assert refusal(lambda a: checks.require_at_least_one(a, "batch_size", "num_envs"), num_envs=0) == \
        "--num-envs must be at least 1, got 0"
    assert refusal(lambda a: checks.require_positive(a, "learning_rate"), learning_rate=0.0) == \
        "--learning-rate must be positive, got 0.0"
    assert refusal(lambda a: checks.require_unit_interval(a, "gamma", "gae_lambda"), gae_lambda=1.5) == \
        "--gae-lambda must lie in [0, 1], got 1.5"
    assert refusal(lambda a: checks.require_not_negative(a, "learning_rate", "gamma", "seed"), gamma=-1.0) == \
        "--learning-rate, --gamma and --seed cannot be negative"
    assert refusal(lambda a: checks.require_not_negative(a, "gamma"), gamma=-1.0) == "--gamma cannot be negative"
    assert refusal(lambda a: checks.require_at_most(a, "buffer_size", "batch_size"), batch_size=17) == \
        "--batch-size (17) cannot exceed --buffer-size (16)"
    assert refusal(lambda a: checks.require_dividing(a, "update_timesteps", "num_envs"), num_envs=5) == \
        "--num-envs (5) must divide --update-timesteps (12)"


def passes(check, **fields) -> bool:
    try:
        check(Args(**fields))
    except ValueError:
        return False
    return True


def test_each_bound_holds_on_its_edge_and_an_option_left_off_is_not_checked():
    # the edge passes, one step past it is refused: each check draws its line where its message says
    at_least_one = lambda a: checks.require_at_least_one(a, "batch_size", "num_envs")  # noqa: E731
    assert passes(at_least_one, num_envs=1) and not passes(at_least_one, num_envs=0)
    positive = lambda a: checks.require_positive(a, "learning_rate", "gae_lambda")  # noqa: E731
    assert passes(positive, learning_rate=1e-12) and not passes(positive, learning_rate=0.0)
    assert passes(positive, gae_lambda=None) and not passes(positive, gae_lambda=0.0)  # None: the option is off
    unit = lambda a: checks.require_unit_interval(a, "gamma", "gae_lambda")  # noqa: E731
    assert passes(unit, gamma=0.0) and passes(unit, gamma=1.0) and not passes(unit, gamma=1.0 + 1e-9)
    assert passes(unit, gae_lambda=None) and not passes(unit, gae_lambda=-1e-9)
    not_negative = lambda a: checks.require_not_negative(a, "learning_rate")  # noqa: E731
    assert passes(not_negative, learning_rate=0.0) and not passes(not_negative, learning_rate=-1e-12)
    at_most = lambda a: checks.require_at_most(a, "buffer_size", "batch_size")  # noqa: E731
    assert passes(at_most, batch_size=16) and not passes(at_most, batch_size=17)
    dividing = lambda a: checks.require_dividing(a, "update_timesteps", "num_envs")  # noqa: E731
    assert passes(dividing, num_envs=12) and passes(dividing, num_envs=3) and not passes(dividing, num_envs=5)


def test_the_run_flags_are_checked():
    assert refusal(checks.check_run_flags, seed=-1) == "--seed must lie in [0, 2**31), got -1"
    assert refusal(checks.check_run_flags, seed=2**31).startswith("--seed must lie in")
    assert refusal(checks.check_run_flags, torch_threads=0) == "--torch-threads must be at least 1, got 0"
    assert refusal(checks.check_run_flags, eval_episodes=-1) == "--eval-episodes and --checkpoint-frequency cannot be negative"
    assert refusal(checks.check_run_flags, pause_at_step=-5) == "--pause-at-step cannot be negative"
    assert refusal(checks.check_run_flags, resume="R", load_model="M") == \
        "--resume continues a training run: not with --load-model"
    checks.check_run_flags(Args())


def test_cuda_is_refused_where_torch_sees_none(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert refusal(checks.check_run_flags, cuda=True) == "--cuda: torch sees no CUDA device here; --no-cuda trains on the CPU"
    checks.check_run_flags(Args(cuda=False))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    checks.check_run_flags(Args(cuda=True))


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: --cuda trains (the test below)")
@pytest.mark.parametrize("script", ["ddqn", "ppo", "ppo_continuous"])
def test_cuda_without_a_gpu_is_one_line_and_exit_2(script, capsys):
    # through the script's own command line, in this process: the refusal is check_run_flags' ValueError, which
    # the shell sees as the same one line and exit 2 (test_ddqn's unknown env id from the shell)
    assert_cli_error(importlib.import_module(f"cleanrl_style.{script}"), ["--cuda"],
                     "--cuda: torch sees no CUDA device here; --no-cuda trains on the CPU", capsys)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: --cuda is refused (the test above)")
@pytest.mark.parametrize("script, objects", [("ddqn", "q_network"), ("ppo", "agent"), ("ppo_continuous", "agent")])
def test_cuda_trains_on_the_gpu(script, objects, tmp_path):
    module = importlib.import_module(f"cleanrl_style.{script}")
    args, _ = module.cli(["--cuda", "--total-timesteps", "600", "--runs-dir", str(tmp_path)]
                         + (["--update-timesteps", "300"] if script != "ddqn" else ["--learning-starts", "100"]))
    summary = module.main(args)
    assert all(p.device.type == "cuda" for p in summary["objects"][objects].parameters())


def test_the_runs_folder_is_made_or_refused(tmp_path):
    checks.check_runs_dir(str(tmp_path / "new" / "runs"))
    assert os.path.isdir(tmp_path / "new" / "runs")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=f"--runs-dir {tmp_path / 'file'} is a file, not a folder"):
        checks.check_runs_dir(str(tmp_path / "file"))
    with pytest.raises(ValueError, match="--output's folder /proc/nope: cannot make the folder"):
        checks.check_runs_dir("/proc/nope", "--output's folder")
    if os.geteuid() != 0:  # root writes anywhere
        os.chmod(tmp_path / "new", 0o500)
        with pytest.raises(ValueError, match="the folder is not writable"):
            checks.check_runs_dir(str(tmp_path / "new"))


def test_storage_that_cannot_fit_is_refused_before_it_is_allocated():
    checks.check_memory(1024, "--buffer-size")
    with pytest.raises(ValueError, match=r"^--buffer-size need about 9\d{8}\.\d GiB of memory; this machine has"):
        checks.check_memory(10**18, "--buffer-size")


def test_the_env_must_exist_and_have_the_scripts_action_space():
    observation_space, action_space = checks.check_env("CartPole-v1", gym.spaces.Discrete, "needs discrete")
    assert observation_space.shape == (4,) and action_space.n == 2
    with pytest.raises(ValueError, match="unknown environment id 'NoSuch-v0' .not in gymnasium's registry."):
        checks.check_env("NoSuch-v0", gym.spaces.Discrete, "")
    with pytest.raises(ValueError) as error:
        checks.check_env("Pendulum-v1", gym.spaces.Discrete, "toy.py needs a discrete action space; '{env_id}' has {action_space}")
    assert str(error.value).startswith("toy.py needs a discrete action space; 'Pendulum-v1' has Box(")


@pytest.mark.slow
def test_the_vector_mode_must_fit_the_env_and_the_flags(monkeypatch):
    assert refusal(checks.check_vector_mode, vector_mode="native", env_id="LunarLander-v3").startswith(
        "gymnasium has no native vector env for 'LunarLander-v3'")
    assert refusal(checks.check_vector_mode, vector_mode="native", capture_video=True) == \
        "--capture-video needs --vector-mode sync, async or split, not native"
    assert refusal(checks.check_vector_mode, vector_mode="envpool", env_id=COUNTING_ENV_ID) == \
        f"EnvPool has no '{COUNTING_ENV_ID}'; use --vector-mode sync or async"
    checks.check_vector_mode(Args(vector_mode="native"))
    monkeypatch.setitem(sys.modules, "envpool", None)  # `import envpool` now raises ImportError
    assert refusal(checks.check_vector_mode, vector_mode="envpool") == \
        '--vector-mode envpool needs EnvPool: pip install -e ".[envpool]"'
