"""Checkpoints and saved models. Both are read with `torch.load(weights_only=True)`, so a file
never runs code: they hold tensors and plain values only, random streams included. Both are
written atomically (beside their path, then renamed over it), so a full disk or a kill mid-write
leaves the file before intact; the checkpoint before the last is kept too, for one that a crash
leaves unreadable. A resumed run may change its budgets and outputs, nothing else. A run that
diverges stops naming its last good checkpoint. A checkpoint holds its run's model as well, so
that an unfinished run can be evaluated."""

from __future__ import annotations

import dataclasses
import glob
import io
import math
import os
import random
import sys

import numpy as np
import torch
import torch.nn as nn
from gymnasium.wrappers.utils import RunningMeanStd

from cleanrl_style.plumbing.runfolder import MODEL_SUFFIX

CHECKPOINT = "checkpoint.pt"
# the layout of a checkpoint's fields, one more where a change leaves the scripts unable to go on from an older one
# (1: unnumbered; 2: the PPO collectors' reward statistics as return_mean/var/count, like the observations')
CHECKPOINT_FORMAT = 2
# the flags a resumed run may change: its budgets, its outputs, its threads, whether its update is compiled
# (those its Args have)
RESUMABLE = ("total_timesteps", "total_episodes", "checkpoint_frequency", "eval_episodes", "eval_stochastic",
             "save_model", "capture_video", "compile", "torch_threads", "runs_dir", "resume", "pause_at_step")


class CheckpointError(ValueError):
    """A checkpoint or saved model that cannot be read or does not fit the run; the message says why."""


class Diverged(RuntimeError):
    """A loss or a weight that is no longer finite; the message names the step and the last good checkpoint."""


def read_file(path: str) -> dict:
    """A checkpoint or a saved model, loaded without running code from the file: tensors and plain
    values only (`weights_only`), so a tampered file is refused."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    except Exception as error:  # truncated, corrupt, or holding objects other than tensors and plain values
        lines = [line.strip() for line in str(error).splitlines() if line.strip()] or [type(error).__name__]
        refusal = [line.split(" was not an allowed")[0] for line in lines if "WeightsUnpickler error" in line]
        raise CheckpointError(f"{path} cannot be read ({(refusal or lines)[0]})") from None


def write_file(path: str, state: dict, keep_previous: bool = False) -> None:
    """`state` into `path` atomically: serialised first, written beside `path`, then renamed over it
    (with `keep_previous`, the file there before becomes path.previous). A write that fails (a full
    disk, a quota, a file-size limit, an I/O error) raises its OSError with the partial file removed
    and the file before untouched."""
    buffer = io.BytesIO()
    torch.save(state, buffer)  # in memory: the disk's errors then come from `write`, as OSError
    try:
        with open(path + ".partial", "wb") as f:
            f.write(buffer.getbuffer())
    except OSError:
        if os.path.exists(path + ".partial"):
            os.remove(path + ".partial")
        raise
    if keep_previous and os.path.exists(path):
        os.replace(path, path + ".previous")
    os.replace(path + ".partial", path)


def write_checkpoint(run_dir: str, state: dict) -> str:
    """`state` into run_dir/checkpoint.pt atomically; the checkpoint before is kept as
    checkpoint.pt.previous, for one that a crash leaves unreadable."""
    path = os.path.join(run_dir, CHECKPOINT)
    write_file(path, {"format": CHECKPOINT_FORMAT, **state}, keep_previous=True)
    return path


def read_checkpoint(run_dir: str, script: str) -> tuple[dict, str]:
    """The newest readable checkpoint that `script` ("ppo.py") wrote into the run folder, and its
    path; an unreadable one is reported in one line on stderr and the one before it taken."""
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"--resume {run_dir}: no such run folder")
    path = os.path.join(run_dir, CHECKPOINT)
    candidates = [p for p in (path, path + ".previous") if os.path.exists(p)]
    if not candidates:
        raise CheckpointError(f"--resume {run_dir}: the run folder has no {CHECKPOINT} (see --checkpoint-frequency)")
    for candidate in candidates:
        try:
            state = read_file(candidate)
        except CheckpointError as error:
            if candidate == candidates[-1]:
                raise CheckpointError(f"{error}, and there is no checkpoint before it") from None
            print(f"{script}: {error}; using the checkpoint before it", file=sys.stderr)
            continue
        if not isinstance(state, dict) or state.get("script") != script:
            raise CheckpointError(f"{candidate} is not a checkpoint of {script}")
        if (written := state.get("format", 1)) != CHECKPOINT_FORMAT:
            age = ("another" if not isinstance(written, int) else "an older" if written < CHECKPOINT_FORMAT
                   else "a newer")
            raise CheckpointError(f"{candidate} was written by {age} version of {script} (checkpoint format {written}, "
                                  f"this one reads {CHECKPOINT_FORMAT}) and cannot be resumed; start the run again")
        return state, candidate


def resumed_args(args, saved: dict):
    """`args` for continuing a checkpoint's run, whose flags were `saved`: only RESUMABLE flags may
    differ; any other difference raises ValueError naming the flag."""
    resumable = [name for name in RESUMABLE if hasattr(args, name)]
    for field in dataclasses.fields(args):
        value, before = getattr(args, field.name), saved.get(field.name, getattr(args, field.name))
        if field.name not in resumable and value != before:
            raise ValueError(f"{as_flag(field.name)} is {value} but the checkpoint's run has {before}; a resumed run "
                             f"keeps its flags except {', '.join(as_flag(name) for name in resumable)}")
    return args


def as_flag(name: str) -> str:
    """An Args field's flag: total_timesteps -> --total-timesteps."""
    return "--" + name.replace("_", "-")


def random_streams(generators: dict[str, np.random.Generator]) -> dict:
    """Every random stream's state as plain values: python's, torch's and the named numpy
    generators' (numpy's global stream is seeded, but nothing draws from it)."""
    return {"python": random.getstate(), "torch": torch.get_rng_state(),
            **{name: generator.bit_generator.state for name, generator in generators.items()}}


def restore_random_streams(states: dict, generators: dict[str, np.random.Generator]) -> None:
    random.setstate(states["python"])
    torch.set_rng_state(states["torch"])
    for name, generator in generators.items():
        generator.bit_generator.state = states[name]


def check_finite(losses: dict[str, float], network: nn.Module, global_step: int, checkpoint: str | None) -> None:
    """Raise Diverged where a loss or a weight of `network` is NaN or infinite."""
    bad = [f"{name} {value}" for name, value in losses.items() if not math.isfinite(value)]
    if not all(bool(torch.isfinite(p).all()) for p in network.parameters()):
        bad.append("a weight that is not finite")
    if bad:
        raise Diverged(f"diverged at step {global_step} ({', '.join(bad)}); "
                       f"the last good checkpoint is {checkpoint or 'none (see --checkpoint-frequency)'}")


# --- saved models ---------------------------------------------------------------------------------


def model(script: str, env_id: str, **state) -> dict:
    """A trained network's weights and what it needs to act (`state`: tensors and plain values),
    with the script and env that `read_model` checks: what --save-model writes, and a checkpoint holds."""
    return {"script": script, "env_id": env_id, **state}


def save_model(path: str, script: str, env_id: str, **state) -> None:
    write_file(path, model(script, env_id, **state))


def read_model(path: str, script: str, env_id: str, network_key: str) -> dict:
    """What --load-model names: a model that `script` saved, one of its checkpoints (an unfinished
    run's too), or a run folder (its model, else its checkpoint); return the model. CheckpointError
    where it is none of these, or of another env."""
    if os.path.isdir(path):
        models = sorted(glob.glob(os.path.join(glob.escape(path), "*" + MODEL_SUFFIX)))
        if not models and not os.path.exists(os.path.join(path, CHECKPOINT)):
            raise CheckpointError(f"--load-model {path}: the run folder has no saved model (*{MODEL_SUFFIX}) "
                                  f"and no {CHECKPOINT}")
        saved = read_file(models[-1]) if models else read_checkpoint(path, script)[0]
    else:
        saved = read_file(path)
    if isinstance(saved, dict) and saved.get("script") == script and "args" in saved:  # a checkpoint
        if "model" not in saved:
            raise CheckpointError(f"--load-model {path}: a checkpoint written before checkpoints held their model "
                                  "(resume its run to write one)")
        saved = saved["model"]
    if not isinstance(saved, dict) or saved.get("script") != script or network_key not in saved:
        raise CheckpointError(f"--load-model {path}: not a model saved by {script} --save-model, nor one of its "
                              "checkpoints or run folders")
    if saved["env_id"] != env_id:
        raise CheckpointError(f"--load-model {path}: trained on {saved['env_id']}, not {env_id} "
                              f"(pass its preset or --env-id {saved['env_id']})")
    return saved


def load_weights(network: nn.Module, state_dict: dict, path: str) -> nn.Module:
    """`state_dict` into `network`; CheckpointError, in one line, where the weights do not fit it."""
    try:
        network.load_state_dict(state_dict)
    except RuntimeError as error:
        raise CheckpointError(f"--load-model {path}: its weights do not fit the network "
                              f"({str(error).splitlines()[-1].strip()})") from None
    return network


def saved_statistics(rms: RunningMeanStd | None) -> dict | None:
    """A running mean and variance (gymnasium's RunningMeanStd, as the PPO scripts normalise by) as a
    saved model holds it; None for none."""
    if rms is None:
        return None
    return {"mean": torch.from_numpy(rms.mean), "var": torch.from_numpy(rms.var), "count": float(rms.count)}


def statistics_values(rms: RunningMeanStd | None, prefix: str = "") -> dict:
    """What `running_statistics` reads back: `prefix` + mean and var (array copies) and count, each None
    without statistics."""
    if rms is None:
        return dict.fromkeys((prefix + "mean", prefix + "var", prefix + "count"))
    # arrays even of one value (a scalar statistic's update leaves numpy scalars), which a checkpoint keeps as tensors
    return {prefix + "mean": np.array(rms.mean), prefix + "var": np.array(rms.var), prefix + "count": float(rms.count)}


def running_statistics(values: dict | None, prefix: str = "") -> RunningMeanStd | None:
    """A running mean and variance from what a saved model, a checkpoint or a collector's report holds:
    `prefix` + mean, var and count (arrays or tensors); None where it holds none."""
    if values is None or values[prefix + "mean"] is None:
        return None
    rms = RunningMeanStd(shape=np.shape(values[prefix + "mean"]))
    rms.mean, rms.var = np.asarray(values[prefix + "mean"]), np.asarray(values[prefix + "var"])
    rms.count = values[prefix + "count"]
    return rms
