"""Reproduce the report's hyperparameter study: presets x seeds, each run a subprocess of its
script with its own flags, `--workers` at a time, on this machine or on Ray.

    python benchmarks/reproduce.py                            # every report preset, seeds 1-5
    python benchmarks/reproduce.py --fast                     # ... and the -fast presets beside them
    python benchmarks/reproduce.py --presets ddqn:cartpole ddqn:cartpole-buffer-500 --seeds 3
    python benchmarks/reproduce.py --backend ray --ray-address auto   # over a Ray cluster

A run goes to <runs-root>/<sweep>/<script>/<preset>/seed-<k>/: the script's TensorBoard run
folder and log.txt, its stdout and stderr. A run never outlives the sweep that started it (the
kernel kills it when the sweep dies, however it dies), and a job folder has one writer: the
sweep that runs it holds an fcntl lock on its `sweep.lock`, which the kernel releases when that
sweep dies, so a second sweep of the same name skips what the first is running ("running
elsewhere") and takes over what a dead one left. The scripts write completed.json into their run
folder when they finish, so running the same command again skips finished runs, resumes an
interrupted or killed run from the last checkpoint it wrote (--resume), and re-runs from the
start one that left no checkpoint. Failures are listed at the end with their logs' last lines.
`python benchmarks/plot.py --sweeps <sweep>` then draws the study's figures and table.
A script imports its plumbing from the cleanrl_style package; a run is started with the folder
above its scripts first on PYTHONPATH, so that a copy of cleanrl_style/ (--scripts-dir) runs with
its own package, and a Ray task ships the package beside the script.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import fcntl
import glob
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal

import tyro

from cleanrl_style.plumbing.runfolder import COMPLETED, read_run
from common import (RUNS_DIR, SCRIPTS, SCRIPTS_DIR, fail, make_folder, parse_case, record_path, script_module,
                    script_presets, write_record)

LOG_FILE = "log.txt"
LOCK_FILE = "sweep.lock"
# one thread per run: several runs share the cores, and torch's threads would fight over them
ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def default_presets(fast: bool = False, scripts_dir: str = SCRIPTS_DIR) -> list[str]:
    """Every report preset of the three scripts as 'script:preset', with the -fast ones if asked."""
    chosen = []
    for script in SCRIPTS:
        for name, preset in script_presets(script, scripts_dir).items():
            if preset.from_report or (fast and name.endswith("-fast")):
                chosen.append(f"{script}:{name}")
    return chosen


@dataclass
class Config:
    sweep: str = "report"
    """name of the sweep: its runs go to <runs-root>/<sweep>/"""
    presets: list[str] | None = None
    """'script:preset' pairs to run (default: every report preset of ddqn, ppo and ppo_continuous)"""
    fast: bool = False
    """also run the -fast presets (plot.py draws them beside the report's)"""
    seeds: int = 5
    """each preset runs this many seeds, from --first-seed on"""
    first_seed: int = 1
    """the first seed: 1 for the study, 1001 on for a tune.py study's finalists on more of its own seeds"""
    workers: int = os.cpu_count() or 1
    """runs at a time on the local backend (each with one torch thread)"""
    backend: Literal["local", "ray"] = "local"
    """local: subprocesses on this machine; ray: one Ray task per run (pip install -e '.[ray]')"""
    ray_address: str | None = None
    """the Ray cluster to join ('auto', 'ray://head:10001'); none starts Ray on this machine"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps (runs/ at the top of the repository)"""
    records_root: str | None = None
    """also keep each finished run's record (benchmarks/common.py) under <records-root>/<sweep>/, where a
    run with a record counts as finished: the study's records are committed (benchmarks/results/records)"""
    extra: str = ""
    """flags for every run, as one string after '=': --extra='--total-timesteps 20000'"""
    eval_episodes: int = 10
    """each run ends with this many deterministic episodes of its final policy (0: none; --extra overrides)"""
    scripts_dir: str = SCRIPTS_DIR
    """the folder of the scripts to run (a modified copy, say)"""
    log_lines: int = 15
    """how many of a failed run's last log lines are shown"""


@dataclass(eq=False)  # jobs are told apart by identity
class Job:
    script: str
    preset: str
    seed: int
    job_dir: str
    argv: list[str]
    resume: str | None = None  # the run folder (under job_dir) of an interrupted run to resume
    record: str | None = None  # where the finished run's record goes (--records-root)

    @property
    def name(self) -> str:
        return f"{self.script}:{self.preset} seed {self.seed}"


def plan(config: Config) -> list[Job]:
    """The sweep's jobs, in order; raises ValueError on an unknown script, preset or flag."""
    if config.seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {config.seeds}")
    if config.first_seed < 0:
        raise ValueError(f"--first-seed cannot be negative, got {config.first_seed}")
    if config.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {config.workers}")
    if config.eval_episodes < 0:
        raise ValueError(f"--eval-episodes cannot be negative, got {config.eval_episodes}")
    entries = config.presets if config.presets is not None else default_presets(config.fast, config.scripts_dir)
    if config.presets is not None and config.fast:
        entries = entries + [e for e in default_presets(True, config.scripts_dir) if e.endswith("-fast") and e not in entries]
    extra = shlex.split(config.extra)
    sweep_dir = os.path.join(config.runs_root, config.sweep)
    jobs, modules = [], {}
    for entry in entries:
        script, preset = parse_case(entry)
        if script not in modules:
            modules[script] = script_module(script, config.scripts_dir)
        if preset not in modules[script].PRESETS:
            raise ValueError(f"{script}.py has no preset '{preset}'; it has: {', '.join(modules[script].PRESETS)}")
        check_flags(modules[script], script, preset, extra)
        for seed in range(config.first_seed, config.first_seed + config.seeds):
            job_dir = os.path.join(sweep_dir, script, preset, f"seed-{seed}")
            argv = [preset, "--seed", str(seed), "--torch-threads", "1", "--eval-episodes", str(config.eval_episodes),
                    *extra]
            record = None if config.records_root is None else record_path(config.records_root, config.sweep, script,
                                                                                           preset, seed)
            jobs.append(Job(script, preset, seed, job_dir, argv, record=record))
    return jobs


def check_flags(module, script: str, preset: str, extra: list[str]) -> None:
    """Parse the flags as the script will, so that a bad one stops the sweep before any run."""
    try:
        module.cli([preset, *extra])
    except SystemExit as error:
        if error.code:
            raise ValueError(f"{script}.py {preset} rejects --extra='{shlex.join(extra)}' (its message is above)") from None


def resumable_run(job_dir: str) -> str | None:
    """The newest run folder under job_dir that holds a checkpoint (its name), or None."""
    found = glob.glob(os.path.join(glob.escape(job_dir), "*", "checkpoint.pt*"))
    folders = sorted({os.path.basename(os.path.dirname(path)) for path in found if not path.endswith(".partial")})
    return folders[-1] if folders else None


def prepare(job: Job) -> None:
    """Before a job runs again: keep the interrupted run it can resume (and its log), clear the rest,
    which would mix with the new run (the lock file stays: this sweep holds it)."""
    job.resume = resumable_run(job.job_dir)
    clear(job.job_dir, keep={LOCK_FILE} if job.resume is None else {LOCK_FILE, job.resume, LOG_FILE})


def clear(folder: str, keep: set[str]) -> None:
    """Delete everything in `folder` but the entries named in `keep`."""
    for name in os.listdir(folder):
        if name not in keep:
            path = os.path.join(folder, name)
            shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else os.remove(path)


def completed_runs(job_dir: str) -> list[str]:
    """The run folders under job_dir that their script marked finished."""
    return sorted(os.path.dirname(p) for p in glob.glob(os.path.join(glob.escape(job_dir), "*", COMPLETED)))


def finished(job: Job) -> bool:
    """Whether the job has run to its end: a finished run folder, or its record. A finished run
    without its record (a sweep run before --records-root was given) gets one now."""
    runs = completed_runs(job.job_dir)
    if runs and job.record is not None and not os.path.exists(job.record):
        write_record(read_run(runs[-1]), job.record)
    return bool(runs) or (job.record is not None and os.path.exists(job.record))


_children: set[subprocess.Popen] = set()  # the runs in progress, to interrupt them on Ctrl-C
PR_SET_PDEATHSIG = 1
# after SIGTERM, how long the sweep waits for its runs to write their checkpoints before it kills
# them: a scheduler's grace period is 30 s (Slurm, Kubernetes) or more, a checkpoint takes well under 1 s
TERM_WAIT_SECONDS = 120.0


class Terminated(Exception):
    """SIGTERM to the sweep: its runs are stopped at a checkpoint, to be resumed by the next sweep."""


def terminate_on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the wait short
    raise Terminated()


def die_with_the_sweep() -> Callable[[], None]:
    """What a run's process calls before its script starts: the kernel then SIGKILLs it when the
    thread of the sweep that started it dies (Linux's PR_SET_PDEATHSIG), so no run outlives a
    killed sweep. libc is loaded here, before the fork; the child only calls into it."""
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    return lambda: prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def lock_job(job: Job) -> int | None:
    """Take the job folder's lock for this process; None where another live process holds it."""
    return lock_folder(job.job_dir, LOCK_FILE)


def lock_folder(folder: str, name: str) -> int | None:
    """Take the lock `name` in `folder` for this process (an open file that the kernel unlocks when
    the process dies, however it dies); None where another live process holds it."""
    os.makedirs(folder, exist_ok=True)
    fd = os.open(os.path.join(folder, name), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())  # for a reader; the lock itself is the kernel's
    return fd


def run_script(script_path: str, argv: list[str], job_dir: str, resume: str | None = None) -> tuple[int, float]:
    """Run one script into job_dir (its run folder and log.txt), or resume its run folder `resume`
    there (the log goes on); return the exit code and seconds."""
    os.makedirs(job_dir, exist_ok=True)
    start = time.perf_counter()
    resuming = ["--resume", os.path.join(job_dir, resume)] if resume else []
    # the folder above the scripts first: a copy of cleanrl_style/ imports its own plumbing
    above = os.path.dirname(os.path.dirname(os.path.abspath(script_path)))
    path = os.pathsep.join([above, *filter(None, [os.environ.get("PYTHONPATH")])])
    with open(os.path.join(job_dir, LOG_FILE), "a" if resume else "w") as log:
        process = subprocess.Popen(
            [sys.executable, script_path, *argv, "--runs-dir", job_dir, *resuming],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, **ONE_THREAD_ENV, "PYTHONPATH": path}, preexec_fn=die_with_the_sweep(),
        )
        _children.add(process)
        try:
            returncode = process.wait()
        finally:
            _children.discard(process)
    return returncode, time.perf_counter() - start


def log_tail(job_dir: str, lines: int) -> list[str]:
    try:
        with open(os.path.join(job_dir, LOG_FILE), errors="replace") as f:
            return f.read().splitlines()[-lines:]
    except OSError:
        return ["(no log)"]


class LocalBackend:
    """Subprocesses on this machine, `workers` at a time (threads only wait on them)."""

    def __init__(self, config: Config):
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=config.workers)
        self.scripts_dir = config.scripts_dir
        self.slots = config.workers

    def submit(self, job: Job) -> concurrent.futures.Future:
        return self.pool.submit(run_script, os.path.join(self.scripts_dir, f"{job.script}.py"), job.argv, job.job_dir,
                                job.resume)

    def wait(self, pending: list, timeout: float) -> list:
        done, _ = concurrent.futures.wait(pending, timeout=timeout, return_when=concurrent.futures.FIRST_COMPLETED)
        return list(done)

    def result(self, future) -> tuple[int, float]:
        return future.result()

    def close(self, cancel: bool = False, signum: int = signal.SIGINT) -> None:
        """With `cancel`, send `signum` to the runs: on SIGINT the scripts close their runs keeping
        what they logged; on SIGTERM they write a checkpoint first. A run still there after
        TERM_WAIT_SECONDS is killed."""
        if cancel:
            running = list(_children)
            for process in running:
                process.send_signal(signum)
            deadline = time.monotonic() + TERM_WAIT_SECONDS
            for process in running:
                try:
                    process.wait(timeout=max(deadline - time.monotonic(), 0.0))
                except subprocess.TimeoutExpired:
                    process.kill()
        self.pool.shutdown(wait=True, cancel_futures=cancel)


def loopback_only() -> None:
    """Have a Ray instance started here listen on 127.0.0.1 alone: Ray's endpoints have no
    authentication, and by default they listen on every interface. Ray reads this switch when it
    is imported, so where it was imported already the same switch is set on it too."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # Ray's switch between a single machine and a cluster
    if "ray" in sys.modules:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False


class RayBackend:
    """One Ray task per run. The task ships the script's source and its plumbing package's, and
    returns the run's files, so the machines of a cluster need the same packages but no shared disk."""

    def __init__(self, config: Config):
        if not config.ray_address:
            loopback_only()
            # Ray starts its workers at nice 15, below whatever else runs here: beside two training runs a
            # tiny 4-run sweep took 488 s there, 47 s at the sweep's own priority (a niced sweep stays niced)
            os.environ.setdefault("RAY_worker_niceness", "0")
        import ray

        self.ray = ray
        if __name__ != "__main__":  # imported (by the tests, say): workers cannot import this module
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        local = {} if config.ray_address else {"num_cpus": config.workers, "_node_ip_address": "127.0.0.1"}
        ray.init(address=config.ray_address, include_dashboard=False, log_to_driver=False, **local)
        self.slots = int(ray.cluster_resources().get("CPU", config.workers))
        self.scripts_dir = config.scripts_dir
        self.task = ray.remote(num_cpus=1, max_retries=0)(run_shipped)
        self.jobs = {}

    def submit(self, job: Job):
        ref = self.task.remote(f"{job.script}.py", shipped_sources(self.scripts_dir, job.script), job.argv,
                               job.resume, job_files(job))
        self.jobs[ref] = job
        return ref

    def wait(self, pending: list, timeout: float) -> list:
        done, _ = self.ray.wait(pending, num_returns=1, timeout=timeout)
        return done

    def result(self, ref) -> tuple[int, float]:
        job = self.jobs.pop(ref)
        try:
            returncode, seconds, files = self.ray.get(ref)
        except Exception as error:  # the task or its node died: report it as the run's log
            os.makedirs(job.job_dir, exist_ok=True)
            with open(os.path.join(job.job_dir, LOG_FILE), "w") as f:
                f.write(f"Ray task failed: {error}\n")
            return 1, 0.0
        clear(job.job_dir, keep={LOCK_FILE})  # the task returns the whole job folder, as it left it
        for relative, data in files.items():
            path = os.path.join(job.job_dir, relative)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                f.write(data)
        return returncode, seconds

    def close(self, cancel: bool = False, signum: int = signal.SIGINT) -> None:
        """Ray's tasks end with the instance: a run cancelled here keeps what its last finished
        task returned, so it starts again from there (a run returns its files when it ends)."""
        self.ray.shutdown()


def job_files(job: Job) -> dict[str, bytes]:
    """The files of the run a job resumes (and its log), by path relative to the job folder."""
    files = {}
    if job.resume:
        for folder, _, names in os.walk(job.job_dir):
            for name in names:
                path = os.path.join(folder, name)
                if path != os.path.join(job.job_dir, LOCK_FILE):  # the lock stays with the sweep
                    with open(path, "rb") as f:
                        files[os.path.relpath(path, job.job_dir)] = f.read()
    return files


def shipped_sources(scripts_dir: str, script: str) -> dict[str, str]:
    """The sources a Ray task runs, by path under a cleanrl_style/ folder: the script, and the plumbing
    package beside it (a copy's own, or else the one this sweep imports)."""
    import cleanrl_style.plumbing

    package = os.path.join(scripts_dir, "plumbing")
    if not os.path.isdir(package):
        package = os.path.dirname(cleanrl_style.plumbing.__file__)
    paths = {f"cleanrl_style/{script}.py": os.path.join(scripts_dir, f"{script}.py"),
             "cleanrl_style/__init__.py": os.path.join(os.path.dirname(package), "__init__.py"),
             **{f"cleanrl_style/plumbing/{name}": os.path.join(package, name)
                for name in sorted(os.listdir(package)) if name.endswith(".py")}}
    sources = {}
    for relative, path in paths.items():
        if os.path.exists(path):
            with open(path) as f:
                sources[relative] = f.read()
    return sources


def run_shipped(script_file: str, sources: dict[str, str], argv: list[str], resume: str | None = None,
                files: dict[str, bytes] | None = None) -> tuple[int, float, dict[str, bytes]]:
    """A Ray task: run a script from its shipped sources (see `shipped_sources`) in a scratch folder,
    resuming the run shipped in `files` if asked; return the exit code, the seconds and every file of
    the job folder, by path relative to it."""
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        for relative, source in sources.items():
            os.makedirs(os.path.dirname(os.path.join(scratch, relative)), exist_ok=True)
            with open(os.path.join(scratch, relative), "w") as f:
                f.write(source)
        script_path = os.path.join(scratch, "cleanrl_style", script_file)
        job_dir = os.path.join(scratch, "job")
        for relative, data in (files or {}).items():
            os.makedirs(os.path.dirname(os.path.join(job_dir, relative)), exist_ok=True)
            with open(os.path.join(job_dir, relative), "wb") as f:
                f.write(data)
        returncode, seconds = run_script(script_path, argv, job_dir, resume)
        files = {}
        for folder, _, names in os.walk(job_dir):
            for name in names:
                path = os.path.join(folder, name)
                with open(path, "rb") as f:
                    files[os.path.relpath(path, job_dir)] = f.read()
    return returncode, seconds, files


class Display:
    """Runs done, running and failed, and the time left: one refreshed line on a terminal, a
    plain line whenever the counts change (or every minute) elsewhere."""

    def __init__(self, total: int, skipped: int, slots: int, known_seconds: dict[str, list[float]]):
        self.total, self.skipped, self.slots = total, skipped, slots
        self.seconds = known_seconds  # per preset, from this sweep's finished runs
        self.tty = sys.stdout.isatty()
        self.last_line, self.last_print = "", 0.0

    def estimate(self, job: Job) -> float | None:
        """The mean seconds of the preset's finished runs, else of the script's, else of any."""
        durations = (self.seconds.get(f"{job.script}:{job.preset}")
                     or [s for key, v in self.seconds.items() if key.startswith(f"{job.script}:") for s in v]
                     or [s for v in self.seconds.values() for s in v])
        return sum(durations) / len(durations) if durations else None

    def seconds_left(self, queued: list[Job], running: dict[Job, float], now: float | None = None) -> float | None:
        """Estimated seconds until every queued and running job is done (running: job -> its start
        on `now`'s clock, perf_counter by default), or None where any job has no estimate."""
        now, work = time.perf_counter() if now is None else now, 0.0
        for job in queued:
            estimate = self.estimate(job)
            if estimate is None:
                return None
            work += estimate
        for job, started in running.items():
            estimate = self.estimate(job)
            if estimate is None:
                return None
            work += max(estimate - (now - started), 0.0)
        return work / max(min(self.slots, len(queued) + len(running)), 1)

    def show(self, done: int, failed: int, queued: list[Job], running: dict[Job, float], final: bool = False) -> None:
        left = self.seconds_left(queued, running)
        left_text = "unknown" if left is None else f"{left / 60:.0f} min" if left >= 90 else f"{left:.0f} s"
        line = (f"{done + self.skipped}/{self.total} done ({self.skipped} skipped), {len(running)} running, "
                f"{failed} failed, time left: {left_text if queued or running else '0 s'}")
        if self.tty:
            print(f"\r{line}\033[K", end="\n" if final else "", flush=True)
        elif final or line.split(", time left")[0] != self.last_line or time.perf_counter() - self.last_print > 60:
            print(line, flush=True)
            self.last_line, self.last_print = line.split(", time left")[0], time.perf_counter()


def known_durations(jobs: list[Job]) -> dict[str, list[float]]:
    """Wall seconds of the sweep's finished runs per preset, as their completed.json says."""
    seconds: dict[str, list[float]] = {}
    for job in jobs:
        for run in completed_runs(job.job_dir):
            with open(os.path.join(run, COMPLETED)) as f:
                seconds.setdefault(f"{job.script}:{job.preset}", []).append(float(json.load(f)["seconds"]))
    return seconds


def sweep(config: Config, jobs: list[Job], make_backend: Callable[[Config], object] | None = None) -> dict:
    """Run the jobs not yet finished and not held by another live sweep; return {'ran': [...],
    'skipped': [...] (finished before), 'elsewhere': [...] (another sweep runs them), 'failed':
    [(job, code, tail)], 'interrupted': bool (Ctrl-C or SIGTERM), 'terminated': bool (SIGTERM)}:
    every job in exactly one of the lists."""
    locks, elsewhere = {}, []
    for job in jobs:
        if finished(job):
            continue
        fd = lock_job(job)
        if fd is None:
            elsewhere.append(job)
        elif finished(job):  # another sweep finished it meanwhile
            os.close(fd)
        else:
            locks[job] = fd
    todo = [job for job in jobs if job in locks]
    skipped = [job for job in jobs if job not in locks and job not in elsewhere]
    outcome = {"ran": [], "skipped": skipped, "elsewhere": elsewhere, "failed": [], "interrupted": False,
               "terminated": False}
    if elsewhere:
        print(f"{len(elsewhere)} runs are running elsewhere (another sweep holds them): "
              f"{', '.join(job.name for job in elsewhere)}")
    if not todo:
        print(f"all {len(jobs)} runs of sweep '{config.sweep}' are finished or running elsewhere")
        return outcome
    try:
        return run_jobs(config, jobs, todo, outcome, locks, make_backend)
    finally:
        for fd in locks.values():
            os.close(fd)


def run_jobs(config: Config, jobs: list[Job], todo: list[Job], outcome: dict, locks: dict,
             make_backend: Callable[[Config], object] | None) -> dict:
    """`sweep`'s work on the jobs it holds the locks of; each lock goes as its job ends."""
    for job in todo:
        prepare(job)
    resumed = [job.name for job in todo if job.resume]
    if resumed:
        print(f"resuming {len(resumed)} interrupted runs from their checkpoints: {', '.join(resumed)}")
    backend = (make_backend or (RayBackend if config.backend == "ray" else LocalBackend))(config)
    display = Display(len(jobs) - len(outcome["elsewhere"]), len(outcome["skipped"]), backend.slots,
                      known_durations(jobs))
    queued, running, futures = list(todo), {}, {}
    on_main_thread = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, terminate_on_sigterm) if on_main_thread else None
    try:
        while queued or running:
            while queued and len(running) < backend.slots:
                job = queued.pop(0)
                futures[backend.submit(job)] = job
                running[job] = time.perf_counter()
            display.show(len(outcome["ran"]), len(outcome["failed"]), queued, running)
            for future in backend.wait(list(futures), timeout=1.0):
                job = futures.pop(future)
                returncode, seconds = backend.result(future)
                del running[job]
                os.close(locks.pop(job))
                if returncode == 0 and finished(job):
                    outcome["ran"].append(job)
                    display.seconds.setdefault(f"{job.script}:{job.preset}", []).append(seconds)
                else:
                    outcome["failed"].append((job, returncode, log_tail(job.job_dir, config.log_lines)))
        display.show(len(outcome["ran"]), len(outcome["failed"]), queued, running, final=True)
        backend.close()
    except KeyboardInterrupt:
        outcome["interrupted"] = True
        print(f"\ninterrupted: {len(running)} running and {len(queued)} queued runs will run when the sweep runs again",
              file=sys.stderr)
        backend.close(cancel=True)
    except Terminated:
        outcome["interrupted"] = outcome["terminated"] = True
        print(f"\nterminated (SIGTERM): {len(running)} running runs write their checkpoints (up to "
              f"{TERM_WAIT_SECONDS:.0f} s); they and {len(queued)} queued runs go on when the sweep runs again",
              file=sys.stderr)
        backend.close(cancel=True, signum=signal.SIGTERM)
    finally:
        if on_main_thread:
            signal.signal(signal.SIGTERM, before)
    # runs end in whatever order the workers finish them; list them in the sweep's order
    order = {job: index for index, job in enumerate(jobs)}
    outcome["ran"].sort(key=order.__getitem__)
    outcome["failed"].sort(key=lambda failure: order[failure[0]])
    return outcome


def print_outcome(outcome: dict, config: Config) -> int:
    """Print the failures with their logs' last lines; return the exit code."""
    for job, returncode, tail in outcome["failed"]:
        print(f"\nFAILED {job.name} (exit code {returncode}); {os.path.join(job.job_dir, LOG_FILE)} ends:", file=sys.stderr)
        for line in tail:
            print(f"    {line}", file=sys.stderr)
    print(f"sweep '{config.sweep}': {len(outcome['ran'])} ran, {len(outcome['skipped'])} skipped (finished before), "
          f"{len(outcome['elsewhere'])} running elsewhere, {len(outcome['failed'])} failed; "
          f"runs in {os.path.join(config.runs_root, config.sweep)}")
    if outcome["interrupted"]:
        return 143 if outcome["terminated"] else 130
    return 1 if outcome["failed"] else 0


def main(config: Config) -> int:
    if config.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            fail("reproduce.py", "--backend ray needs Ray: pip install -e '.[ray]'")
    missing = [script for script in SCRIPTS if not os.path.isfile(os.path.join(config.scripts_dir, f"{script}.py"))]
    if missing:
        fail("reproduce.py", f"--scripts-dir {config.scripts_dir} has no {', '.join(s + '.py' for s in missing)}")
    make_folder("reproduce.py", config.runs_root, "--runs-root")
    try:
        jobs = plan(config)
    except ValueError as error:
        fail("reproduce.py", str(error))
    return print_outcome(sweep(config, jobs), config)


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Config)))
