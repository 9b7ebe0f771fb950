"""A training run's set-up and teardown around a script's loop: its run folder and TensorBoard
writer (new, or a checkpoint's run resumed with its curves trimmed to the checkpoint), the seeds,
torch's threads and device, its finished episodes and progress line, the checkpoints it writes,
the stops that end its loop early (Ctrl-C, SIGTERM, a failed collector, divergence, a run folder
that can no longer be written), and its end: the last SPS, the saved model, the evaluation, the
summary, the HParams metrics and completed.json."""

from __future__ import annotations

import dataclasses
import enum
import errno
import os
import random
import signal
import sys
import threading
import time

import numpy as np
import torch
import torch.nn as nn
from threadpoolctl import threadpool_limits

from cleanrl_style.plumbing.checkpoints import (Diverged, check_finite, model, read_checkpoint, restore_random_streams,
                                                resumed_args, save_model, write_checkpoint)
from cleanrl_style.plumbing.episodes import Episodes
from cleanrl_style.plumbing.evaluation import evaluate
from cleanrl_style.plumbing.logs import PhaseTimer, Progress, log_hparam_metrics, open_writer
from cleanrl_style.plumbing.processes import WorkerFailed
from cleanrl_style.plumbing.runfolder import EVAL_FILE, mark_completed, model_path, new_run_dir, run_summary

# the errors of a file that cannot be written: a full disk, a quota, a file-size limit, an I/O
# error, a folder made read-only or unwritable
WRITE_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS, errno.EACCES, errno.EPERM}


class Terminated(Exception):
    """SIGTERM (a scheduler's, before its SIGKILL): the loop stopped at its next safe point, its
    checkpoint written."""


class WriteFailed(RuntimeError):
    """A checkpoint could not be written; the message names the step and the checkpoint kept."""


class Stop(enum.Enum):
    """What ended a run's loop before its budget (NONE: nothing did, or nothing yet)."""

    NONE = "none"
    INTERRUPTED = "interrupted"  # Ctrl-C
    TERMINATED = "terminated"  # SIGTERM, at the checkpoint after it
    PAUSED = "paused"  # --pause-at-step, at its checkpoint
    FAILED = "failed"  # a second process that died or raised, a file that could not be written
    DIVERGED = "diverged"  # a loss or a weight that is not finite


# what ends a training loop early, keeping what it logged: Ctrl-C, SIGTERM, a failed collector,
# divergence, a file of the run that cannot be written (OSError: TensorBoard's writer raises its
# own; `Training.stop` lets any other OSError through)
STOPS = (KeyboardInterrupt, Terminated, WorkerFailed, Diverged, WriteFailed, OSError)


def seed_everything(args) -> torch.device:
    """Seed python, numpy and torch with args.seed, set torch's and BLAS's threads and determinism, and return
    the device to train on (CUDA where asked)."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    threadpool_limits(args.torch_threads, user_api="blas")  # numpy's acting (plumbing.numpy_nets)
    return torch.device("cuda" if args.cuda else "cpu")  # checks.check_run_flags refused --cuda without CUDA


class Training:
    """One run of the script named `script` with `args`, started from `preset`. A run with an
    episode budget (DDQN's total_episodes) counts episodes as well as steps: its progress shows
    both and it logs charts/episodic_return_by_episode. The script sets `model_state` to a function that
    returns its model's state (save_model's keywords): --save-model writes it, and every checkpoint
    holds it. SIGTERM makes the next `checkpoint_due` true, and the checkpoint then ends the loop; a
    Ctrl-C that did not end it (see ask_to_interrupt) ends it at the next `checkpoint_due`."""

    def __init__(self, script: str, args, preset: str = ""):
        self.script, self.args = script, args
        self.restored, self.checkpoint_path = read_checkpoint(args.resume, script) if args.resume else (None, None)
        if self.restored:
            resumed_args(args, self.restored["args"])
        self.dir = args.resume or new_run_dir(args)
        self.writer = open_writer(self.dir, args, preset, self.restored)
        self.device = seed_everything(args)
        self.counts_episodes = hasattr(args, "total_episodes")
        self.timer = PhaseTimer("env", "act", "update")
        self.progress = Progress(args.total_timesteps, args.total_episodes if self.counts_episodes else None)
        self.start_time = time.perf_counter() - (self.restored["seconds"] if self.restored else 0.0)
        self.episodes = Episodes(args.num_envs, self.writer, self.start_time, by_episode=self.counts_episodes)
        if self.restored:
            self.episodes.restore(self.restored["episodes"])
            where = f", episode {len(self.episodes.returns)}" if self.counts_episodes else ""
            print(f"resuming {self.dir} at step {self.restored['global_step']}{where}", file=sys.stderr)
        self.checkpoint_seconds: list[float] = []  # the seconds of each checkpoint
        # the one stop state; `asked` is a stop that the next checkpoint carries out (SIGTERM, the pause)
        self.stopped_by, self.asked, self.failure = Stop.NONE, Stop.NONE, None
        self.sps_logged_at = -1
        self.model_state = dict
        # set by end_training, which finish reads
        self.global_step, self.seconds, self.final_sps, self.model_path = 0, 0.0, 0, None
        # SIGTERM only asks: a second one during the checkpoint changes nothing, and the processes
        # this one forks (the collector, async envs) keep the handler and go on until they are told
        self.sigterm = self.sigint = None
        self.ctrl_c = False  # Ctrl-C came: KeyboardInterrupt was raised (see ask_to_interrupt)
        if threading.current_thread() is threading.main_thread():
            self.sigterm = signal.signal(signal.SIGTERM, self.ask_to_terminate)
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where Ctrl-C is ignored
                self.sigint = signal.signal(signal.SIGINT, self.ask_to_interrupt)

    def ask_to_terminate(self, signum, frame) -> None:
        self.asked = Stop.TERMINATED

    def ask_to_interrupt(self, signum, frame) -> None:
        """Ctrl-C raises KeyboardInterrupt where the loop is, as by default, and is remembered: where
        library code catches it unseen (torch's compiled code calls back into Python from C++), the
        next `checkpoint_due` raises it again, so that a Ctrl-C is never lost."""
        self.ctrl_c = True
        raise KeyboardInterrupt

    @property
    def terminating(self) -> bool:
        """Whether the next checkpoint ends the loop (SIGTERM came, or --pause-at-step is reached)."""
        return self.asked is not Stop.NONE

    @property
    def interrupted(self) -> bool:
        return self.stopped_by is Stop.INTERRUPTED

    @property
    def terminated(self) -> bool:
        """Ended at a checkpoint that a resume goes on from: SIGTERM's or the pause's."""
        return self.stopped_by in (Stop.TERMINATED, Stop.PAUSED)

    @property
    def diverged(self) -> bool:
        return self.stopped_by is Stop.DIVERGED

    def restore(self, generators: dict[str, np.random.Generator], **modules) -> None:
        """From the checkpoint: each module's state (networks, optimizers: `q_network=q_network`
        loads the checkpoint's "q_network"), python's, torch's and the named random streams."""
        for key, module in modules.items():
            module.load_state_dict(self.restored[key])
        restore_random_streams(self.restored["random_streams"], generators)

    @property
    def stopped(self) -> bool:
        """Whether a stop ended the loop before its budget (the run is then not marked finished)."""
        return self.stopped_by is not Stop.NONE

    def sps(self, global_step: int) -> int:
        return int(global_step / max(time.perf_counter() - self.start_time, 1e-9))

    def log_sps(self, global_step: int) -> int:
        sps = self.sps(global_step)
        self.writer.add_scalar("charts/SPS", sps, global_step)
        self.sps_logged_at = global_step
        return sps

    def log_timings(self, global_step: int) -> int:
        """charts/SPS and the phases' shares of wall time since the last call; return the SPS."""
        sps = self.log_sps(global_step)
        self.timer.log(self.writer, global_step)
        return sps

    def show_progress(self, global_step: int) -> None:
        self.progress.update(global_step, self.episodes.recent_mean(empty=0.0), self.sps(global_step),
                             len(self.episodes.returns))

    def checkpoint_due(self, step_before: int, global_step: int, at_end: bool) -> bool:
        """Whether the steps from `step_before` to `global_step` crossed a multiple of
        --checkpoint-frequency, or the run is `at_end` (a checkpoint is written there too), or
        SIGTERM came or --pause-at-step is reached (with --checkpoint-frequency 0 too; a run whose
        budget ends there finishes instead)."""
        every = self.args.checkpoint_frequency
        if self.ctrl_c:
            raise KeyboardInterrupt
        if self.args.pause_at_step and global_step >= self.args.pause_at_step and not at_end:
            self.asked = Stop.PAUSED
        return self.terminating or bool(every) and (at_end or global_step // every > step_before // every)

    def checkpoint(self, global_step: int, **state) -> None:
        """Write a checkpoint at `global_step`: the script, its flags, the counters, the finished
        episodes, the model and `state` (tensors and plain values: what the loop needs to go on).
        Raise WriteFailed where it cannot be written, and Terminated once it is, after SIGTERM."""
        started = time.perf_counter()
        try:
            self.checkpoint_path = write_checkpoint(self.dir, {
                "script": self.script, "args": dataclasses.asdict(self.args), "global_step": global_step,
                "seconds": started - self.start_time, "episodes": self.episodes.state(),
                "model": model(self.script, self.args.env_id, **self.model_state()), **state})
        except OSError as error:
            raise WriteFailed(f"cannot write a checkpoint at step {global_step} ({error.strerror}); "
                              f"{self.kept()}") from None
        self.checkpoint_seconds.append(time.perf_counter() - started)
        if self.terminating:
            raise Terminated()

    def kept(self) -> str:
        """Which checkpoint a failed write leaves, in words."""
        if self.checkpoint_path is None:
            return "no checkpoint was written"
        return f"the last checkpoint, {self.checkpoint_path}, is kept"

    def check_finite(self, losses: dict[str, float], network: nn.Module, global_step: int) -> None:
        """Raise Diverged, naming the last good checkpoint, where a loss or a weight is not finite."""
        check_finite(losses, network, global_step, self.checkpoint_path)

    def stop(self, error: BaseException, global_step: int) -> None:
        """A stop (one of STOPS) ended the loop at `global_step`: say so in one line. An OSError
        other than a file that cannot be written is no stop: it is raised again."""
        if isinstance(error, KeyboardInterrupt):
            self.stopped_by = Stop.INTERRUPTED
            where = f", episode {len(self.episodes.returns)}" if self.counts_episodes else ""
            print(f"\ninterrupted at step {global_step}{where}; closing the run", file=sys.stderr)
        elif isinstance(error, Terminated):
            self.stopped_by = self.asked
            why = "paused (--pause-at-step)" if self.asked is Stop.PAUSED else "terminated (SIGTERM)"
            print(f"\n{why} at step {global_step}; the checkpoint is {self.checkpoint_path}; "
                  f"resume with: python cleanrl_style/{self.script} --resume {self.dir}", file=sys.stderr)
        elif isinstance(error, OSError) and error.errno not in WRITE_ERRORS:
            raise error
        elif isinstance(error, (WriteFailed, OSError)):
            self.write_failed(global_step, error)
        else:
            self.failure = str(error)
            self.stopped_by = Stop.DIVERGED if isinstance(error, Diverged) else Stop.FAILED
            print(f"\n{self.failure}; stopping the run at step {global_step}", file=sys.stderr)

    def write_failed(self, global_step: int, error: OSError | WriteFailed) -> None:
        """A file of the run could not be written: a failure, told in one line that names the
        checkpoint kept (the first such failure only: what follows it fails for the same reason)."""
        if self.failure is None:
            self.failure = str(error) if isinstance(error, WriteFailed) else (
                f"cannot write the run folder at step {global_step} ({error.strerror}); {self.kept()}")
            if self.stopped_by is Stop.NONE:  # a stop before it stays what ended the run (its exit status)
                self.stopped_by = Stop.FAILED
            print(f"\n{self.failure}", file=sys.stderr)

    def end_training(self, global_step: int) -> str | None:
        """After the loop, whatever ended it: the wall seconds, the last SPS, the progress line
        closed, and with --save-model the model saved unless it diverged (its last checkpoint is the
        model then); return the model's path. SIGTERM then ends the process at once, as by default."""
        self.global_step = global_step
        self.seconds = time.perf_counter() - self.start_time
        self.final_sps = int(global_step / max(self.seconds, 1e-9))
        self.progress.update(global_step, self.episodes.recent_mean(empty=0.0), self.final_sps,
                             len(self.episodes.returns))
        self.progress.close()
        self.model_path = model_path(self.dir, self.args.exp_name) if self.args.save_model else None
        try:
            if self.sps_logged_at != global_step:  # once per step
                self.writer.add_scalar("charts/SPS", self.final_sps, global_step)
            if self.model_path and not self.diverged:
                save_model(self.model_path, self.script, self.args.env_id, **self.model_state())
            self.writer.flush()
        except OSError as error:
            self.write_failed(global_step, error)
        if self.sigterm is not None:
            signal.signal(signal.SIGTERM, self.sigterm)
        if self.sigint is not None:
            signal.signal(signal.SIGINT, self.sigint)
        return self.model_path

    def evaluate(self, act, kind: str) -> list[float] | None:
        """--eval-episodes episodes of the final policy `act` (see evaluation.evaluate), unless a stop ended the run."""
        if not self.args.eval_episodes or self.stopped:
            return None
        return evaluate(self.args, self.writer, self.dir, act, kind)

    def finish(self, eval_returns: list[float] | None, objects: dict, **fields) -> dict:
        """The run's summary (runfolder.run_summary, with `fields`), logged as the HParams metrics and,
        for a run that was not stopped, written to completed.json; returned with `objects` (the
        trained networks, for tests and benchmarks)."""
        summary = run_summary(self.dir, self.episodes, self.global_step, self.final_sps, self.seconds, **fields,
                              interrupted=self.interrupted, terminated=self.terminated, failure=self.failure,
                              model_path=self.model_path, eval_returns=eval_returns, checkpoint=self.checkpoint_path,
                              checkpoint_seconds=self.checkpoint_seconds,
                              resumed_at_step=self.restored["global_step"] if self.restored else None)
        try:
            log_hparam_metrics(self.writer, summary)
            self.writer.close()
            if not self.stopped:
                mark_completed(self.dir, summary)
        except OSError as error:
            self.write_failed(self.global_step, error)
            summary["failure"] = self.failure
        return {**summary, "objects": objects}


def print_outcome(summary: dict) -> int:
    """Print what a run (or an evaluation of a saved model) left, and how to look at it; return the
    exit status: 0 finished, 1 failed, 130 interrupted (Ctrl-C), 143 terminated (SIGTERM)."""
    if "returns" in summary:
        print(f"returns written to {os.path.join(summary['run_dir'], EVAL_FILE)}")
        return 0
    print(f"run folder: {summary['run_dir']}")
    print(f"episodes {summary['episodes']}, steps {summary['global_step']}, SPS {summary['sps']}")
    print(f"mean return of the last 100 episodes {summary['mean_recent_return']:.1f}; best 100-episode mean "
          f"{summary['best_recent_return']:.1f}, reached at episode {summary['best_recent_return_episode']} "
          f"(step {summary['best_recent_return_step']})")
    print(f"view it with: tensorboard --logdir {os.path.dirname(summary['run_dir'])}")
    return 130 if summary["interrupted"] else 143 if summary["terminated"] else 1 if summary["failure"] else 0
