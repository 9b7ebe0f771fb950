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


def seed_everything(args) -> None:
    """Seed python, numpy and torch with args.seed, and set torch's and BLAS's threads and determinism."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    threadpool_limits(args.torch_threads, user_api="blas")  # numpy's acting (plumbing.numpy_nets)


class RunLog:
    """What a run writes as it trains: its folder (new, or the checkpoint's run it resumes) and
    TensorBoard writer, its finished episodes, the phases' seconds, the SPS and the progress line.
    A run with an episode budget (DDQN's total_episodes) counts episodes as well as steps: its
    progress shows both and it logs charts/episodic_return_by_episode."""

    def __init__(self, args, preset: str, restored: dict | None):
        self.dir = args.resume or new_run_dir(args)
        self.writer = open_writer(self.dir, args, preset, restored)
        self.counts_episodes = hasattr(args, "total_episodes")
        self.timer = PhaseTimer("env", "act", "update")
        self.progress = Progress(args.total_timesteps, args.total_episodes if self.counts_episodes else None)
        self.start_time = time.perf_counter() - (restored["seconds"] if restored else 0.0)
        self.episodes = Episodes(args.num_envs, self.writer, self.start_time, by_episode=self.counts_episodes)
        if restored:
            self.episodes.restore(restored["episodes"])
        self.sps_logged_at = -1

    def where(self, global_step: int) -> str:
        """`global_step` in words, with the episode count where the run counts episodes."""
        return f"step {global_step}" + (f", episode {len(self.episodes.returns)}" if self.counts_episodes else "")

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

    def show_progress(self, global_step: int, sps: int | None = None) -> None:
        self.progress.update(global_step, self.episodes.recent_mean(empty=0.0),
                             self.sps(global_step) if sps is None else sps, len(self.episodes.returns))


class Stops:
    """A run's one stop state (`stopped_by`: what ended its loop before its budget; `asked`: a stop
    that the next checkpoint carries out) and the signals that set it, from `catch_signals` until
    `release`. SIGTERM only asks: a second one during the checkpoint changes nothing, and the
    processes the run forks (the collector, async envs) keep the handler and go on until told.
    Ctrl-C raises KeyboardInterrupt where the loop is, as by default, and is remembered: where
    library code catches it unseen (torch's compiled code calls back into Python from C++), `check`
    raises it again, so that a Ctrl-C is never lost."""

    def __init__(self):
        self.stopped_by, self.asked, self.failure = Stop.NONE, Stop.NONE, None
        self.ctrl_c = False
        self.handlers: dict[int, object] = {}  # the handlers before the run's, put back by `release`

    def catch_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # Python runs signal handlers in the main thread only
        self.handlers[signal.SIGTERM] = signal.signal(signal.SIGTERM, self.ask_to_terminate)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where Ctrl-C is ignored
            self.handlers[signal.SIGINT] = signal.signal(signal.SIGINT, self.ask_to_interrupt)

    def release(self) -> None:
        """The process's own handlers back; but where SIGTERM stopped the run and the process had none (the
        default kills it), further SIGTERMs are ignored: the process is on its way out with the run's status,
        143, and a scheduler's second SIGTERM must not kill it mid-exit (Python's own handlers are gone by
        the end of its shutdown, so only SIG_IGN holds to the last)."""
        for signum, handler in self.handlers.items():
            if signum == signal.SIGTERM and handler == signal.SIG_DFL and self.asked is Stop.TERMINATED:
                handler = signal.SIG_IGN
            signal.signal(signum, handler)
        self.handlers = {}

    def ask_to_terminate(self, signum, frame) -> None:
        self.asked = Stop.TERMINATED

    def ask_to_interrupt(self, signum, frame) -> None:
        self.ctrl_c = True
        raise KeyboardInterrupt

    def check(self) -> None:
        """Raise KeyboardInterrupt where a Ctrl-C came and the loop goes on all the same."""
        if self.ctrl_c:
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

    @property
    def stopped(self) -> bool:
        """Whether a stop ended the loop before its budget (the run is then not marked finished)."""
        return self.stopped_by is not Stop.NONE

    def write_failed(self, message: str) -> None:
        """A file of the run could not be written: the first such failure is the run's (what follows
        it fails for the same reason); a stop before it stays what ended the run (its exit status)."""
        if self.failure is None:
            self.failure = message
            if self.stopped_by is Stop.NONE:
                self.stopped_by = Stop.FAILED
            print(f"\n{message}", file=sys.stderr)


class Training:
    """One run of the script named `script` with `args`, started from `preset`: its `log` (RunLog),
    its `stops` (Stops), its checkpoints and its end. `Training.start` begins it (the seeds, the threads,
    the signal handlers, until `end_training`); the constructor changes nothing outside the run. The
    script sets `model_state` to a function that returns its model's state (save_model's keywords):
    --save-model writes it, and every checkpoint holds it. SIGTERM makes the next `checkpoint_due`
    true, and the checkpoint then ends the loop; a Ctrl-C that did not end it ends it there."""

    def __init__(self, script: str, args, preset: str = ""):
        self.script, self.args = script, args
        self.restored, self.checkpoint_path = read_checkpoint(args.resume, script) if args.resume else (None, None)
        if self.restored:
            resumed_args(args, self.restored["args"])
        self.log, self.stops = RunLog(args, preset, self.restored), Stops()
        # what the scripts' loops use most, by its short name
        log = self.log
        self.dir, self.writer, self.episodes, self.timer = log.dir, log.writer, log.episodes, log.timer
        self.log_sps, self.log_timings, self.show_progress = log.log_sps, log.log_timings, log.show_progress
        self.device = torch.device("cuda" if args.cuda else "cpu")  # checks.check_run_flags refused --cuda without CUDA
        self.checkpoint_seconds: list[float] = []  # the seconds of each checkpoint
        self.model_state = dict
        # set by end_training, which finish reads
        self.global_step, self.seconds, self.final_sps, self.model_path = 0, 0.0, 0, None

    @classmethod
    def start(cls, script: str, args, preset: str = "") -> Training:
        """The run, begun: seeded, torch's threads set, its signal handlers in place until `end_training`."""
        run = cls(script, args, preset)
        seed_everything(args)
        run.stops.catch_signals()
        if run.restored:
            print(f"resuming {run.dir} at {run.log.where(run.restored['global_step'])}", file=sys.stderr)
        return run

    @property
    def stopped(self) -> bool:
        return self.stops.stopped

    @property
    def interrupted(self) -> bool:
        return self.stops.interrupted

    def restore(self, generators: dict[str, np.random.Generator], **modules) -> None:
        """From the checkpoint: each module's state (networks, optimizers: `q_network=q_network`
        loads the checkpoint's "q_network"), python's, torch's and the named random streams."""
        for key, module in modules.items():
            module.load_state_dict(self.restored[key])
        restore_random_streams(self.restored["random_streams"], generators)

    def checkpoint_due(self, step_before: int, global_step: int, at_end: bool) -> bool:
        """Whether the steps from `step_before` to `global_step` crossed a multiple of
        --checkpoint-frequency, or the run is `at_end` (a checkpoint is written there too), or
        SIGTERM came or --pause-at-step is reached (with --checkpoint-frequency 0 too; a run whose
        budget ends there finishes instead). A Ctrl-C that the loop outlived is raised here."""
        self.stops.check()
        every = self.args.checkpoint_frequency
        if self.args.pause_at_step and global_step >= self.args.pause_at_step and not at_end:
            self.stops.asked = Stop.PAUSED
        return self.stops.terminating or bool(every) and (at_end or global_step // every > step_before // every)

    def checkpoint(self, global_step: int, **state) -> None:
        """Write a checkpoint at `global_step`: the script, its flags, the counters, the finished
        episodes, the model and `state` (tensors and plain values: what the loop needs to go on).
        Raise WriteFailed where it cannot be written, and Terminated once it is, after SIGTERM."""
        started = time.perf_counter()
        try:
            self.checkpoint_path = write_checkpoint(self.dir, {
                "script": self.script, "args": dataclasses.asdict(self.args), "global_step": global_step,
                "seconds": started - self.log.start_time, "episodes": self.episodes.state(),
                "model": model(self.script, self.args.env_id, **self.model_state()), **state})
        except OSError as error:
            raise WriteFailed(f"cannot write a checkpoint at step {global_step} ({error.strerror}); "
                              f"{self.kept()}") from None
        self.checkpoint_seconds.append(time.perf_counter() - started)
        if self.stops.terminating:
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
        stops = self.stops
        if isinstance(error, KeyboardInterrupt):
            stops.stopped_by = Stop.INTERRUPTED
            print(f"\ninterrupted at {self.log.where(global_step)}; closing the run", file=sys.stderr)
        elif isinstance(error, Terminated):
            stops.stopped_by = stops.asked
            why = "paused (--pause-at-step)" if stops.asked is Stop.PAUSED else "terminated (SIGTERM)"
            print(f"\n{why} at step {global_step}; the checkpoint is {self.checkpoint_path}; "
                  f"resume with: python cleanrl_style/{self.script} --resume {self.dir}", file=sys.stderr)
        elif isinstance(error, OSError) and error.errno not in WRITE_ERRORS:
            raise error
        elif isinstance(error, (WriteFailed, OSError)):
            self.write_failed(global_step, error)
        else:
            stops.failure = str(error)
            stops.stopped_by = Stop.DIVERGED if isinstance(error, Diverged) else Stop.FAILED
            print(f"\n{stops.failure}; stopping the run at step {global_step}", file=sys.stderr)

    def write_failed(self, global_step: int, error: OSError | WriteFailed) -> None:
        """A file of the run could not be written: a failure, told in one line that names the checkpoint kept."""
        self.stops.write_failed(str(error) if isinstance(error, WriteFailed) else
                                f"cannot write the run folder at step {global_step} ({error.strerror}); {self.kept()}")

    def end_training(self, global_step: int) -> str | None:
        """After the loop, whatever ended it: the wall seconds, the last SPS, the progress line
        closed, and with --save-model the model saved unless it diverged (its last checkpoint is the
        model then); return the model's path. The signals are then the process's again (SIGTERM ends
        it at once, as by default, unless one stopped the run: see Stops.release)."""
        self.global_step = global_step
        self.seconds = time.perf_counter() - self.log.start_time
        self.final_sps = int(global_step / max(self.seconds, 1e-9))
        self.show_progress(global_step, self.final_sps)
        self.log.progress.close()
        self.model_path = model_path(self.dir, self.args.exp_name) if self.args.save_model else None
        try:
            if self.log.sps_logged_at != global_step:  # once per step
                self.writer.add_scalar("charts/SPS", self.final_sps, global_step)
            if self.model_path and not self.stops.diverged:
                save_model(self.model_path, self.script, self.args.env_id, **self.model_state())
            self.writer.flush()
        except OSError as error:
            self.write_failed(global_step, error)
        self.stops.release()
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
        stops = self.stops
        summary = run_summary(self.dir, self.episodes, self.global_step, self.final_sps, self.seconds, **fields,
                              interrupted=stops.interrupted, terminated=stops.terminated, failure=stops.failure,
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
            summary["failure"] = stops.failure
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
