"""The command line every script shares: `SCRIPT [PRESET] [--flag value ...]`, parsed by tyro
into the script's Args with the preset's values as defaults (a resumed run's defaults are its
checkpoint's flags), and bad input refused in one line on stderr with exit status 2."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from dataclasses import dataclass
from typing import NoReturn

import tyro

from cleanrl_style.plumbing.checkpoints import read_checkpoint, resumed_args


@dataclass
class RunFlags:
    """The flags of a run that every script has besides its hyperparameters, first in each script's
    Args (which gives its own defaults and words where they differ)."""

    exp_name: str = "run"
    """the name of this experiment, part of the run folder's name"""
    seed: int = 1
    """seed of python, numpy, torch and the environments"""
    torch_deterministic: bool = True
    """set `torch.backends.cudnn.deterministic`"""
    cuda: bool = False
    """train on CUDA (refused where there is none; small networks train faster on the CPU)"""
    compile: bool = True
    """compile the update from the script's loss with torch.compile (the faster on the CPU here); off: eager autograd"""
    torch_threads: int = 1
    """threads of torch and of numpy's BLAS; one is fastest for these small networks on a 2-core machine"""
    runs_dir: str = "runs"
    """the folder that holds the run folders"""
    capture_video: bool = False
    """record videos of the first environment's episodes into the run folder"""
    save_model: bool = False
    """save the trained networks into the run folder at the end, also when interrupted"""
    eval_episodes: int = 0
    """after training, run this many greedy episodes and log their mean and std"""
    eval_stochastic: bool = False
    """evaluate by sampling actions instead of taking the greedy ones"""
    load_model: str | None = None
    """evaluate this saved model (--save-model's file) for --eval-episodes episodes (10 if 0), without training"""
    checkpoint_frequency: int = 100_000
    """environment steps between checkpoints into the run folder, plus one at the end (0: none)"""
    resume: str | None = None
    """continue the run in this run folder from its checkpoint; other flags must match it, except the budgets"""
    pause_at_step: int = 0
    """stop at the first checkpoint at or past this env step, as SIGTERM does, for --resume to go on (0: never)"""


@dataclass(frozen=True)
class Preset:
    """A setting: one line on what the report found with it (or what it adds beyond the report),
    its Args, and whether it is one of the report's own settings."""

    description: str
    args: object
    from_report: bool = True


BEYOND = dict(from_report=False)  # Preset(..., **BEYOND): a setting beyond the report


def named(prefix: str, presets: dict[str, Preset]) -> dict[str, Preset]:
    """Each preset's runs are named after it: exp_name '<prefix>-<key>'."""
    return {key: dataclasses.replace(preset, args=dataclasses.replace(preset.args, exp_name=f"{prefix}-{key}"))
            for key, preset in presets.items()}


@dataclass(frozen=True)
class Script:
    """What the plumbing needs to know of a script: its name ("ppo.py", as --help, its refusals,
    checkpoints and models name it), the title --help starts with, its Args and presets, and the
    action spaces it can train on (`needs`: the refusal of another, with {env_id} and {action_space})."""

    name: str
    title: str
    args_type: type
    presets: dict[str, Preset]
    default_preset: str
    action_space: type
    needs: str


def fail(script: str, message: str) -> NoReturn:
    print(f"{script}: error: {message}", file=sys.stderr)
    sys.exit(2)


@contextlib.contextmanager
def refusals(script: str):
    """Within it, a ValueError (which every check raises, CheckpointError included) ends the
    process with its message as one line and exit status 2."""
    try:
        yield
    except ValueError as error:
        fail(script, str(error))


def flag_value(argv: list[str], flag: str) -> str | None:
    """The value given to `flag` in argv ('--flag value' or '--flag=value'), or None."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def parse(script: Script, argv: list[str] | None = None):
    """`[PRESET] [--flag value ...]` as the script's Args and the name of the preset they start
    from ('' for a resumed run named by no preset, whose flags default to its checkpoint's).
    An unknown preset, an unreadable checkpoint and a flag a resumed run may not change are refused."""
    argv = list(sys.argv[1:] if argv is None else argv)
    name = None
    if argv and not argv[0].startswith("-"):
        name = argv.pop(0)
        if name not in script.presets:
            fail(script.name, f"unknown preset '{name}'; choose one of: {', '.join(script.presets)}")
    saved = None
    if (resume_dir := flag_value(argv, "--resume")) is not None:
        with refusals(script.name):
            saved = read_checkpoint(resume_dir, script.name)[0]["args"]
    names = {field.name for field in dataclasses.fields(script.args_type)}
    from_preset = name is not None or saved is None
    default = (script.presets[name or script.default_preset].args if from_preset
               else script.args_type(**{k: v for k, v in saved.items() if k in names}))
    listing = "\n".join(f"  {key:<27} {preset.description}" for key, preset in script.presets.items())
    this = f"preset '{name or script.default_preset}'" if from_preset else "the checkpoint's run"
    description = (f"{script.title}. Usage: {script.name} [PRESET] [FLAGS]; this is {this}.\n\n"
                   f"Presets (default '{script.default_preset}'):\n{listing}")
    args = tyro.cli(script.args_type, default=default, args=argv, description=description, prog=script.name)
    if saved is not None:
        with refusals(script.name):
            resumed_args(args, saved)
    preset = (name or script.default_preset) if from_preset else ""
    return args, preset



def command_line(script: Script, argv: list[str] | None, check, load):
    """`parse`, then the script's `check(args)` (which returns the env's sizes) and, with --load-model,
    `load(args, *sizes)`, so that a model that cannot act here is refused too; bad input ends the
    process with one line on stderr. Return the Args and their preset."""
    args, preset = parse(script, argv)
    with refusals(script.name):
        sizes = check(args)
        if args.load_model:
            load(args, *sizes)
    return args, preset
