"""TensorBoard and the terminal: a run's writer with CleanRL's hyperparameter table and
TensorBoard's HParams, or, for a resumed run, its events up to the checkpoint; the HParams
metrics at its end; the shares of wall time its phases take; and its progress line. A full disk
under the event file ends the run in one line (no writer thread's traceback)."""

from __future__ import annotations

import dataclasses
import glob
import math
import os
import sys
import threading
import time

import numpy as np
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing.runfolder import COMPLETED

BY_EPISODE = ("charts/episodic_return_by_episode",)  # tags whose step is the episode's number
# the metrics of TensorBoard's HParams table, logged at a run's end: tag -> what it is
HPARAM_METRICS = {"hparams/final_return": "final return (last 100 episodes)",
                  "hparams/best_return": "best 100-episode mean", "hparams/eval_return": "evaluation return",
                  "hparams/sps": "SPS", "hparams/seconds": "wall seconds"}


def quiet_writer_thread() -> None:
    """TensorBoard writes its event file from a thread of its own, and a write that fails there (a
    full disk) ends the thread with a traceback; the training loop gets the same error at its next
    log and tells it in one line (training.Training.stop), so the thread's traceback is left out."""
    from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread

    previous = threading.excepthook
    if getattr(previous, "quiet_writer_thread", False):
        return

    def hook(failed) -> None:
        if not (isinstance(failed.thread, _AsyncWriterThread) and isinstance(failed.exc_value, OSError)):
            previous(failed)

    hook.quiet_writer_thread = True
    threading.excepthook = hook


def open_writer(run_dir: str, args, preset: str, restored: dict | None) -> SummaryWriter:
    """The run's TensorBoard writer. A new run starts with the hyperparameter table and the HParams
    of `args` and `preset`; a resumed one keeps its events up to the checkpoint `restored`, and is
    unfinished again (no completed.json) until its new end."""
    quiet_writer_thread()
    old_events = sorted(glob.glob(os.path.join(glob.escape(run_dir), "events.out.tfevents.*"))) if restored else []
    writer = SummaryWriter(run_dir)
    if restored:
        keep_events_until(old_events, writer, restored["global_step"], len(restored["episodes"]["returns"]))
        if os.path.exists(os.path.join(run_dir, COMPLETED)):
            os.remove(os.path.join(run_dir, COMPLETED))
    else:
        writer.add_text("hyperparameters", hyperparameter_table(args))
        write_hparams(writer, args, preset, run_dir)
    return writer


def hyperparameter_table(args) -> str:
    """CleanRL's table of every Args field, as Markdown for TensorBoard's text tab."""
    return "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in dataclasses.asdict(args).items())


def keep_events_until(paths: list[str], writer: SummaryWriter, global_step: int, episodes: int) -> None:
    """Copy the events of the run's old TensorBoard files `paths` up to the checkpoint (its global
    step, or its episode count for BY_EPISODE tags; no evaluation and no HParams metrics, which the
    resumed run logs at its own end) into `writer`'s new file, then delete the old files: the
    resumed curves go on with nothing logged twice. Events that two files share (a resume cut
    short between the copy and the deletion) are copied once."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event

    seen = set()
    for path in paths:
        for data in RawEventFileLoader(path).Load():  # as written (the other loaders convert the values)
            event = Event.FromString(data)
            if not event.HasField("summary") or not event.summary.value:
                continue  # the file's version record, which the new file has its own of
            tag = event.summary.value[0].tag
            limit = episodes if tag in BY_EPISODE else global_step
            ended = tag.startswith("eval/") or tag in HPARAM_METRICS  # what the run's end logged
            if event.step <= limit and not ended and data not in seen:
                seen.add(data)
                writer.file_writer.add_event(event, walltime=event.wall_time)
    writer.flush()
    for path in paths:
        os.remove(path)


def write_hparams(writer: SummaryWriter, args, preset: str, run_dir: str) -> None:
    """TensorBoard's HParams data (its own summary API): every Args field, and the preset the run
    was started from ('' for none), as a hyperparameter under the same keys in every run of a
    script, so that a sweep's runs share one table; a field that may be None is always text, so
    that each key keeps one type. The metrics (HPARAM_METRICS) are logged by `log_hparam_metrics`."""
    from tensorboard.plugins.hparams import summary_v2 as hp

    values = {"preset": preset}
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        values[field.name] = str(value) if "None" in str(field.type) else value
    metrics = [hp.Metric(tag, display_name=name) for tag, name in HPARAM_METRICS.items()]
    writer.file_writer.add_summary(hp.hparams_config_pb(hparams=[hp.HParam(k) for k in values], metrics=metrics))
    writer.file_writer.add_summary(hp.hparams_pb(values, trial_id=os.path.basename(run_dir)))


def explained_variance(predicted: np.ndarray, target: np.ndarray) -> float:
    """1 - Var(target - predicted) / Var(target), a critic's losses/explained_variance: 1 is
    perfect, 0 no better than the mean."""
    target_var = np.var(target)
    return float("nan") if target_var == 0 else float(1 - np.var(target - predicted) / target_var)


def log_hparam_metrics(writer: SummaryWriter, summary: dict) -> None:
    """The HParams table's metrics from a run's summary (no evaluation return without one)."""
    values = {"hparams/final_return": summary["mean_recent_return"], "hparams/best_return": summary["best_recent_return"],
              "hparams/eval_return": np.mean(summary["eval_returns"]) if summary["eval_returns"] else None,
              "hparams/sps": summary["sps"], "hparams/seconds": summary["seconds"]}
    for tag, value in values.items():
        if value is not None and math.isfinite(value):
            writer.add_scalar(tag, value, summary["global_step"])


class PhaseTimer:
    """Wall seconds spent in the loop's phases, logged as shares of the time between two logs
    (charts/time_env, charts/time_act, charts/time_update; the rest is storage, bookkeeping and
    logging), so that a run says where its time goes. `with timer("env"): ...` times a phase.
    Seconds that another process spent in parallel (`add`) overlap, so the shares may sum past 1."""

    def __init__(self, *phases: str):
        self.seconds = dict.fromkeys(phases, 0.0)
        self.since = time.perf_counter()
        self.phase = ""
        self.seen_elsewhere = None  # another process's totals at the last `add_elsewhere`

    def __call__(self, phase: str) -> PhaseTimer:
        self.phase = phase
        return self

    def __enter__(self) -> None:
        self.started = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.seconds[self.phase] += time.perf_counter() - self.started

    def add(self, phase: str, seconds: float) -> None:
        """Seconds spent in `phase` elsewhere (in another process, which overlaps with this one's)."""
        self.seconds[phase] += seconds

    def add_elsewhere(self, totals: np.ndarray, *phases: str) -> None:
        """The seconds that another process has spent in `phases` since the last call, given its
        running totals (in shared memory)."""
        seen = np.zeros(len(phases)) if self.seen_elsewhere is None else self.seen_elsewhere
        for phase, total, before in zip(phases, totals, seen):
            self.seconds[phase] += total - before
        self.seen_elsewhere = np.array(totals, dtype=np.float64)

    def log(self, writer: SummaryWriter, global_step: int) -> None:
        now = time.perf_counter()
        for phase, seconds in self.seconds.items():
            writer.add_scalar(f"charts/time_{phase}", seconds / max(now - self.since, 1e-9), global_step)
            self.seconds[phase] = 0.0
        self.since = now


class Progress:
    """A tqdm bar on a terminal; elsewhere (logs, CI) a plain line every few seconds, the first one
    soon, to say that training runs. A run that ends at an episode or a step budget, whichever comes
    first (`total_episodes`), shows the larger of the two fractions done."""

    def __init__(self, total_timesteps: int, total_episodes: int | None = None, every_seconds: float = 5.0,
                 first_after: float = 1.0):
        self.total_timesteps, self.total_episodes = total_timesteps, total_episodes
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            if total_episodes is None:
                self.bar = tqdm(total=total_timesteps, unit="step", unit_scale=True, dynamic_ncols=True)
            else:
                self.bar = tqdm(total=100, bar_format="{l_bar}{bar}| {elapsed}<{remaining}{postfix}",
                                dynamic_ncols=True)
        self.every_seconds = every_seconds
        self.next_print = time.perf_counter() + first_after

    def update(self, global_step: int, recent_return: float, sps: int, episodes_done: int = 0) -> None:
        counting_episodes = self.total_episodes is not None
        if self.bar is not None and counting_episodes:
            done = 100 * max(episodes_done / self.total_episodes, global_step / self.total_timesteps)
            self.bar.update(min(done, 100) - self.bar.n)
            self.bar.set_postfix(episode=episodes_done, step=global_step, ret=f"{recent_return:.1f}", sps=sps)
        elif self.bar is not None:
            self.bar.update(min(global_step, self.bar.total) - self.bar.n)
            self.bar.set_postfix(ret=f"{recent_return:.1f}", sps=sps)
        elif time.perf_counter() >= self.next_print:
            episode = f"episode {episodes_done} " if counting_episodes else ""
            print(f"{episode}step {global_step} mean return {recent_return:.1f} SPS {sps}", flush=True)
            self.next_print = time.perf_counter() + self.every_seconds

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
