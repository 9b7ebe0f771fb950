"""Tests of cleanrl_style/plumbing/cli.py on a script of its own: presets as defaults, flags over
them, a resumed run's defaults, the refusals in one line, and the run flags a script's Args inherit."""

import dataclasses
import os
import subprocess
import sys
from dataclasses import dataclass

import gymnasium as gym
import pytest

from cleanrl_style.plumbing import cli
from cleanrl_style.plumbing.checkpoints import write_checkpoint


@dataclass
class Args(cli.RunFlags):
    """A script's Args."""

    exp_name: str = "toy"
    """the name of this experiment"""
    checkpoint_frequency: int = 7
    """steps between checkpoints, in this script's words"""

    learning_rate: float = 0.1
    """Adam's step size"""
    total_timesteps: int = 100
    """steps to train for"""


PRESETS = cli.named("toy", {"small": cli.Preset("a small step", Args(learning_rate=0.01)),
                            "big": cli.Preset("beyond the report: a big step", Args(learning_rate=1.0), **cli.BEYOND)})
SCRIPT = cli.Script("toy.py", "A toy", Args, PRESETS, default_preset="small", action_space=gym.spaces.Discrete,
                    needs="toy.py needs a discrete action space; '{env_id}' has {action_space}")


def test_presets_name_their_runs_and_say_whether_they_are_the_reports():
    assert [preset.args.exp_name for preset in PRESETS.values()] == ["toy-small", "toy-big"]
    assert PRESETS["small"].from_report and not PRESETS["big"].from_report


def test_a_preset_gives_the_defaults_and_flags_override_them():
    assert cli.parse(SCRIPT, []) == (dataclasses.replace(PRESETS["small"].args), "small")
    args, preset = cli.parse(SCRIPT, ["big", "--total-timesteps", "5", "--seed", "4"])
    assert (args.learning_rate, args.total_timesteps, args.seed, args.exp_name, preset) == (1.0, 5, 4, "toy-big", "big")


def test_the_run_flags_come_first_with_the_scripts_own_defaults_and_words(capsys):
    names, run_flags = [field.name for field in dataclasses.fields(Args)], dataclasses.fields(cli.RunFlags)
    assert names[:len(run_flags)] == [field.name for field in run_flags]
    assert names[len(run_flags):] == ["learning_rate", "total_timesteps"]
    assert Args().checkpoint_frequency == 7
    with pytest.raises(SystemExit):
        cli.parse(SCRIPT, ["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "steps between checkpoints, in this script's words" in out and "seed of python, numpy, torch" in out
    assert "A toy. Usage: toy.py [PRESET] [FLAGS]; this is preset 'small'." in out
    assert "big beyond the report: a big step" in out


def one_line_exit(capsys, call, message: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        call()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and err.startswith("toy.py: error: ") and message in err, err


def test_an_unknown_preset_is_refused_in_one_line(capsys):
    one_line_exit(capsys, lambda: cli.parse(SCRIPT, ["nope"]), "unknown preset 'nope'; choose one of: small, big")


def test_a_resumed_run_defaults_to_its_checkpoints_flags_and_keeps_them(tmp_path, capsys):
    saved = dataclasses.asdict(dataclasses.replace(PRESETS["big"].args, total_timesteps=50))
    write_checkpoint(str(tmp_path), {"script": "toy.py", "args": saved})
    args, preset = cli.parse(SCRIPT, ["--resume", str(tmp_path), "--total-timesteps", "80"])
    assert (args.learning_rate, args.total_timesteps, preset) == (1.0, 80, "")  # no preset named
    assert cli.flag_value(["--resume", "X"], "--resume") == cli.flag_value(["--resume=X"], "--resume") == "X"
    one_line_exit(capsys, lambda: cli.parse(SCRIPT, ["--resume", str(tmp_path), "--learning-rate", "3"]),
                  "--learning-rate is 3.0 but the checkpoint's run has 1.0")
    one_line_exit(capsys, lambda: cli.parse(SCRIPT, ["--resume", str(tmp_path / "nope")]), "no such run folder")


def test_the_command_line_checks_the_args_and_a_model_before_anything_starts(capsys):
    calls = []

    def check(args):
        calls.append("check")
        if args.seed == 9:
            raise ValueError("--seed cannot be 9 here")
        return 4, 2

    def load(args, obs_dim, n_actions):
        calls.append(("load", obs_dim, n_actions))

    assert cli.command_line(SCRIPT, ["big"], check, load)[1] == "big" and calls == ["check"]
    cli.command_line(SCRIPT, ["--load-model", "M"], check, load)
    assert calls[1:] == ["check", ("load", 4, 2)]
    one_line_exit(capsys, lambda: cli.command_line(SCRIPT, ["--seed", "9"], check, load), "--seed cannot be 9 here")


@pytest.mark.slow
def test_each_script_runs_as_a_file_and_as_a_module_with_the_same_help():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    commands = {(name, how): [sys.executable, *([os.path.join(root, "cleanrl_style", f"{name}.py")] if how == "file"
                                               else ["-m", f"cleanrl_style.{name}"]), "--help"]
                for name in ("ddqn", "ppo", "ppo_continuous") for how in ("file", "module")}
    processes = {key: subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd="/")
                 for key, command in commands.items()}  # from anywhere: the package is installed
    outputs = {key: process.communicate(timeout=120) for key, process in processes.items()}
    for name in ("ddqn", "ppo", "ppo_continuous"):
        (out, err), (module_out, _) = outputs[name, "file"], outputs[name, "module"]
        assert processes[name, "file"].returncode == 0 and out.startswith(f"usage: {name}.py "), err
        assert module_out == out
