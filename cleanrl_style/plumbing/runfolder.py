"""The run folder: its name, what a run leaves in it (the TensorBoard events, completed.json with
the run's summary, the saved model, eval.json), and the reader that the benchmarks use, beside
the writer, so that every file and tag name is defined once."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import numpy as np

RETURN_TAG = "charts/episodic_return"
COMPLETED = "completed.json"  # written last, by a run that finished: a sweep skips its folder
EVAL_FILE = "eval.json"  # --load-model's returns
MODEL_SUFFIX = ".cleanrl_model"  # --save-model's file


def new_run_dir(args, suffix: str = "") -> str:
    """runs_dir/{env_id}__{exp_name}{suffix}__{seed}__{unix time}, as CleanRL names its runs."""
    return os.path.join(args.runs_dir, f"{args.env_id}__{args.exp_name}{suffix}__{args.seed}__{int(time.time())}")


def model_path(run_dir: str, exp_name: str) -> str:
    return os.path.join(run_dir, exp_name + MODEL_SUFFIX)


def best_recent_mean(returns: list[float], window: int = 100) -> tuple[float, int]:
    """The best mean return over `window` consecutive episodes (over all of them while there are
    fewer) and the 1-based number of the episode that closes the first such window; (nan, 0)
    without episodes. A run can hold its best and then forget, so the last window alone hides it."""
    if not returns:
        return float("nan"), 0
    window = min(window, len(returns))
    sums = np.cumsum(np.insert(np.asarray(returns, dtype=np.float64), 0, 0.0))
    means = (sums[window:] - sums[:-window]) / window
    best = int(np.argmax(means))
    return float(means[best]), best + window


def run_summary(run_dir: str, episodes, global_step: int, sps: int, seconds: float, **fields) -> dict:
    """The run's plain values, which a script's `main` returns and completed.json holds: steps,
    episodes (an `Episodes`) and their returns, the last and the best 100-episode means, SPS, the
    wall seconds of training (the evaluation after it left out), and `fields`."""
    best_return, best_episode = best_recent_mean(episodes.returns)
    return {
        "run_dir": run_dir,
        "global_step": global_step,
        "episodes": len(episodes.returns),
        "episode_returns": episodes.returns,
        "episode_seconds": episodes.seconds,
        "episode_steps": episodes.steps,
        "mean_recent_return": episodes.recent_mean(),
        "best_recent_return": best_return,
        "best_recent_return_episode": best_episode,
        "best_recent_return_step": episodes.steps[best_episode - 1] if best_episode else 0,
        "sps": sps,
        "seconds": seconds,
        **fields,
    }


def write_json(path: str, values: dict) -> None:
    """`values` into `path` atomically: written beside it, then renamed over it."""
    with open(path + ".partial", "w") as f:
        json.dump(values, f, indent=1)
    os.replace(path + ".partial", path)


def mark_completed(run_dir: str, summary: dict) -> None:
    """Write the summary to completed.json, atomically and last: a sweep (benchmarks/reproduce.py)
    skips a run folder that has it and re-runs one that does not."""
    write_json(os.path.join(run_dir, COMPLETED), summary)


def read_completed(run_dir: str) -> dict:
    """A finished run's summary; {} for a run that did not finish."""
    path = os.path.join(run_dir, COMPLETED)
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


# --- reading runs back --------------------------------------------------------------------------


@dataclass
class Run:
    """One run as the benchmarks read it: its returns in the order the episodes ended, with the env
    step and the wall seconds at which each ended, and its summary (completed.json)."""

    returns: np.ndarray
    steps: np.ndarray
    seconds: np.ndarray
    summary: dict = field(default_factory=dict)


def read_events(run_dir: str):
    """Every scalar and tensor event of a run folder, through tensorboard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(run_dir, size_guidance={"scalars": 0, "tensors": 0})  # 0: keep every event
    accumulator.Reload()
    return accumulator


def read_run(run_dir: str) -> Run:
    """A run folder's episodic returns, read with tensorboard's own event reader. The seconds are
    the script's own (completed.json's episode_seconds, from its start) where it wrote them, else
    the events' wall times from the first event's."""
    accumulator = read_events(run_dir)
    events = accumulator.Scalars(RETURN_TAG) if RETURN_TAG in accumulator.Tags()["scalars"] else []
    start = accumulator.FirstEventTimestamp() if events else 0.0
    summary = read_completed(run_dir)
    seconds = summary.get("episode_seconds")
    if seconds is None or len(seconds) != len(events):
        seconds = [e.wall_time - start for e in events]
    return Run(
        returns=np.array([e.value for e in events], dtype=np.float64),
        steps=np.array([e.step for e in events], dtype=np.int64),
        seconds=np.array(seconds, dtype=np.float64),
        summary=summary,
    )
