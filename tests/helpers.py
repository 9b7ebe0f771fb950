"""Test helpers: a hand-countable environment, TensorBoard event reading, script subprocesses."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import glob
import importlib
import json
import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch.utils.tensorboard import SummaryWriter

from cleanrl_style.plumbing import runfolder
from cleanrl_style.plumbing.checkpoints import CHECKPOINT_FORMAT, CheckpointError, read_checkpoint, read_file
from cleanrl_style.plumbing.rollouts import Pipeline, Serial, split_run
from cleanrl_style.plumbing.runfolder import read_completed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COUNTING_ENV_ID = "CountingEnv-v0"
FAILING_ENV_ID = "FailingEnv-v0"
CHOICE_ENV_ID = "ChoiceEnv-v0"
CONTINUOUS_CHOICE_ENV_ID = "ContinuousChoiceEnv-v0"
INFINITE_REWARD_ENV_ID = "InfiniteRewardEnv-v0"
FAILING_CONTINUOUS_ENV_ID = "FailingContinuousEnv-v0"  # Pendulum that raises


class CountingEnv(gym.Env):
    """Episodes of a fixed length L = 2 + (the seed of its first reset), so envs 0 and 1 of a
    vector env seeded with 1 last 3 and 4 steps. The observation is [L, episode index, t] and
    the reward of step t is t, so an episode's return is L(L+1)/2, and every stored transition
    can be checked for crossing an episode boundary and for its termination flag."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, 1e6, shape=(3,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.length = 3
        self.episode = -1
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.length = 2 + seed
        self.episode += 1
        self.t = 0
        return np.array([self.length, self.episode, self.t], dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.array([self.length, self.episode, self.t], dtype=np.float32)
        return obs, float(self.t), self.t >= self.length, False, {}


def hand_built_rollout(script, *action_dims):
    """A PPO script's Rollout of 3 steps of one env: rewards 1, 2, 3, an episode that terminates
    at the second, V = 0.5 throughout (`action_dims`: ppo_continuous's action size)."""
    rollout = script.Rollout.zeros(3, 1, 1, *action_dims)
    rollout.rewards[:, 0] = [1.0, 2.0, 3.0]
    rollout.terminations[1, 0] = True
    rollout.values[:] = 0.5
    rollout.real[:] = True
    return rollout


class FailingEnv(gym.Env):
    """CartPole (or `env_id`) that raises at its 50th step, as a broken simulator would."""

    def __init__(self, env_id: str = "CartPole-v1"):
        self.env = gym.make(env_id)
        self.observation_space, self.action_space = self.env.observation_space, self.env.action_space
        self.steps = 0

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed)

    def step(self, action):
        self.steps += 1
        if self.steps == 50:
            raise RuntimeError("the simulator broke")
        return self.env.step(action)


class ChoiceEnv(gym.Env):
    """Episodes of 5 steps that start from the same observation whatever the seed; each step pays
    the action (0 or 1), or with continuous actions 1 - |a - 0.5|. The returns depend on the
    policy and its random draws alone, so a resumed run can be compared with an uninterrupted one."""

    LENGTH = 5

    def __init__(self, continuous: bool = False):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self.continuous = continuous
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,)) if continuous else gym.spaces.Discrete(2)
        self.t = 0

    def observation(self):
        return np.array([self.t / self.LENGTH, 1.0], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation(), {}

    def step(self, action):
        self.t += 1
        reward = 1.0 - abs(float(action[0]) - 0.5) if self.continuous else float(action)
        return self.observation(), reward, self.t >= self.LENGTH, False, {}


class InfiniteRewardEnv(ChoiceEnv):
    """ChoiceEnv whose rewards become infinite after 200 steps, as a simulator that blows up would."""

    def __init__(self, continuous: bool = False):
        super().__init__(continuous)
        self.steps = 0

    def step(self, action):
        self.steps += 1
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, float("inf") if self.steps > 200 else reward, terminated, truncated, info


class RunsCode:
    """Unpickling this creates the file `path`: a stand-in for code hidden in a tampered checkpoint."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return open, (self.path, "w")


def register_test_envs() -> None:
    """The test envs above, registered in this process (a forked worker inherits them)."""
    entries = {COUNTING_ENV_ID: CountingEnv, FAILING_ENV_ID: FailingEnv, CHOICE_ENV_ID: ChoiceEnv,
               CONTINUOUS_CHOICE_ENV_ID: lambda: ChoiceEnv(continuous=True), INFINITE_REWARD_ENV_ID: InfiniteRewardEnv,
               FAILING_CONTINUOUS_ENV_ID: lambda: FailingEnv("Pendulum-v1")}
    for env_id, entry_point in entries.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point)


def event_file(run_dir: str) -> str:
    files = glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))
    assert len(files) == 1, f"expected one event file in {run_dir}, found {files}"
    return files[0]


def read_events(run_dir: str) -> EventAccumulator:
    """Every scalar and text event of a run (which must have written one event file)."""
    event_file(run_dir)
    return runfolder.read_events(run_dir)


def scalar_tags(run_dir: str) -> set[str]:
    return set(read_events(run_dir).Tags()["scalars"])


def text_tags(run_dir: str) -> set[str]:
    # add_text is stored as a tensor summary with the text plugin
    return {tag.split("/")[0] for tag in read_events(run_dir).Tags()["tensors"]}


TIME_SHARES = ("charts/time_env", "charts/time_act", "charts/time_update")


def assert_time_shares(run_dir: str, overlapping: bool = False) -> None:
    """The logged phase shares are fractions of the wall time, each measured (env, acting and the
    update all take time), and together never more than the whole. With `overlapping` (a
    collector process steps the envs while the learner updates) only the learner's own share,
    the update, is bounded by the whole: the collector's seconds of a rollout count in the log
    that receives it, and may have begun before the log before."""
    events = read_events(run_dir)
    shares = np.array([[event.value for event in events.Scalars(tag)] for tag in TIME_SHARES])
    assert shares.shape[1] >= 1
    totals = shares[TIME_SHARES.index("charts/time_update")] if overlapping else shares.sum(axis=0)
    assert (shares > 0).all() and (totals <= 1.0 + 1e-6).all(), shares


def run_from_shell(name: str, *argv: str, timeout: float = 120, test_envs: bool = False) -> subprocess.CompletedProcess:
    """The script run as a process; with `test_envs`, as its __main__ with this file's test envs registered."""
    script = os.path.join(ROOT, "cleanrl_style", f"{name}.py")
    command = [sys.executable, script, *argv] if not test_envs else [sys.executable, "-c", (
        "import runpy, sys; sys.path.insert(0, sys.argv[1]); import helpers; helpers.register_test_envs(); "
        "sys.argv = sys.argv[2:]; runpy.run_path(sys.argv[0], run_name='__main__')"), os.path.dirname(__file__), script,
        *argv]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


# bad input that every script refuses in one line, before anything starts
COMMON_BAD_INPUTS = [
    (["--seed", "-1"], "--seed must lie in [0, 2**31), got -1"),
    (["--runs-dir", "/proc/nope"], "--runs-dir /proc/nope: cannot make the folder"),
    (["--runs-dir", __file__], f"--runs-dir {__file__} is a file, not a folder"),
    (["--checkpoint-frequency", "-1"], "--checkpoint-frequency cannot be negative"),
    (["--pause-at-step", "-1"], "--pause-at-step cannot be negative"),
    (["--resume", "/no/such/run"], "--resume /no/such/run: no such run folder"),
    (["--resume", os.path.dirname(__file__)], "the run folder has no checkpoint.pt"),
    (["--load-model", "/no/such.cleanrl_model"], "/no/such.cleanrl_model does not exist"),
    (["--eval-episodes", "-1"], "cannot be negative"),
]


def assert_cli_error(script, argv: list[str], message: str, capsys) -> None:
    """`script.cli(argv)` exits with status 2 and exactly one line on stderr that holds `message`."""
    capsys.readouterr()  # what came before (a training run's lines) is not the refusal's
    with pytest.raises(SystemExit) as exit_info:
        script.cli(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    prog = os.path.basename(script.__file__)
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: ") and message in err, err


def default_sigint() -> None:
    """For Popen's preexec_fn: a child started from a shell's background job inherits SIGINT
    ignored, and Python then never raises KeyboardInterrupt; the tests' Ctrl-C needs the default."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def processes() -> dict[int, tuple[int, str]]:
    """Every live process on the machine: pid -> (parent pid, state), from /proc (zombies left out)."""
    table = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:  # it ended while we looked
                continue
            if fields[0] != "Z":
                table[int(entry)] = (int(fields[1]), fields[0])
    return table


def descendants(pid: int) -> set[int]:
    """The live processes below `pid`: its children, theirs, and so on."""
    table, found, frontier = processes(), set(), {pid}
    while frontier:
        frontier = {child for child, (parent, _) in table.items() if parent in frontier} - found
        found |= frontier
    return found


def listening_addresses(pids: set[int]) -> set[str]:
    """The local addresses on which the processes `pids` listen for TCP connections, from the
    kernel's socket tables (IPv4 as dotted quads; IPv6 as 32 hex digits, ::ffff:a.b.c.d mapped)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:  # gone meanwhile
            pass
    addresses = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[3] == "0A" and fields[9] in inodes:  # 0A: LISTEN
                    address = fields[1].split(":")[0]
                    if len(address) == 8 or address.startswith("0000000000000000FFFF0000"):
                        address = ".".join(str(int(address[-2 * i - 2:len(address) - 2 * i], 16)) for i in range(4))
                    addresses.add(address)
    return addresses


def assert_gone(pids: set[int], within: float = 30.0) -> None:
    """Every process in `pids` ends: no orphan is left running. The wait returns once they are
    gone; `within` is only a ceiling, generous for a loaded 2-core machine."""
    deadline = time.monotonic() + within
    while (alive := pids & set(processes())) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive, f"processes left running: {sorted(alive)}"


def command_line(pid: int) -> str:
    """A process's arguments, NUL-separated ('' where it ended meanwhile)."""
    try:
        with open(f"/proc/{pid}/cmdline") as f:
            return f.read()
    except OSError:
        return ""


def processes_mentioning(text: str) -> set[int]:
    """The live processes whose arguments hold `text` (a run's folder: the script and the processes
    it forked, which keep its arguments)."""
    return {pid for pid in processes() if text in command_line(pid)}


def shared_memory_entries() -> set[str]:
    return set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()


def start_run(name: str, argv: list[str], runs_dir, preexec_fn=default_sigint) -> tuple[subprocess.Popen, list[str]]:
    """Start a script and return it, with the lines it printed, once it prints its first progress
    line (from inside the training loop, after an episode or an update was logged). Waiting for
    the line rather than a fixed time keeps a test right on a slow or loaded machine."""
    process = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "cleanrl_style", f"{name}.py"), *argv, "--runs-dir", str(runs_dir)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn,
    )
    watchdog = threading.Timer(300, process.kill)  # a run that never prints fails the test, never hangs it
    watchdog.start()
    seen = []
    try:
        for line in process.stdout:
            seen.append(line)
            if " mean return " in line:
                break
    finally:
        watchdog.cancel()
    return process, seen


def finish_run(process: subprocess.Popen, seen: list[str], runs_dir):
    """Wait for a run from `start_run`; return (exit status, stdout, stderr, run folder)."""
    out, err = process.communicate(timeout=60)
    (run_name,) = os.listdir(runs_dir)
    return process.returncode, "".join(seen) + out, err, os.path.join(runs_dir, str(run_name))


def assert_a_raising_env_stops_the_run(script, args, capsys, **counts) -> None:
    """A --pipeline run (`args`) whose env raises in the collector (FailingEnv, at its 50th step):
    the run stops with one line naming the error, after the `counts` of its summary (what the
    collector handed over before), not marked finished, the collector gone."""
    summary = script.main(args)
    assert summary["failure"] == "the collector process failed: RuntimeError: the simulator broke"
    assert {name: summary[name] for name in counts} == counts
    assert "the collector process failed: RuntimeError: the simulator broke; stopping the run" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json"))
    assert_gone(descendants(os.getpid()))


def assert_a_killed_worker_stops_the_run(name: str, argv: list[str], runs_dir, worker: str) -> None:
    """SIGKILL a --pipeline run's second process (`worker`: its name, "collector") once the run
    prints progress: the learner stops with one line and exit status 1, the log and the model
    kept, the run not marked finished, and no process or shared-memory entry left."""
    before = shared_memory_entries()
    process, seen = start_run(name, [*argv, "--pipeline", "--save-model"], runs_dir)
    (pid,) = descendants(process.pid)
    os.kill(pid, signal.SIGKILL)
    returncode, _, err, run_dir = finish_run(process, seen, runs_dir)
    assert returncode == 1 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith(f"the {worker} process died (exit code -9); stopping the run")
    assert glob.glob(os.path.join(run_dir, "*.cleanrl_model"))
    assert "charts/episodic_return" in scalar_tags(run_dir)
    assert not os.path.exists(os.path.join(run_dir, "completed.json"))
    assert_gone({pid})
    assert shared_memory_entries() <= before


def assert_a_killed_learner_takes_its_workers(name: str, argv: list[str], runs_dir, workers: int) -> None:
    """SIGKILL a --pipeline run's learner: its `workers` processes (the second process and its env
    processes) end with it. The kernel kills them at once (PR_SET_PDEATHSIG); the test waits for
    them to be gone, and only a generous ceiling, for a loaded machine, fails it."""
    process, _ = start_run(name, [*argv, "--pipeline"], runs_dir)
    pids = descendants(process.pid)
    assert len(pids) == workers
    process.kill()
    process.wait()
    assert_gone(pids)


def interrupt_run(name: str, argv: list[str], runs_dir):
    """Start a script, send SIGINT (Ctrl-C) once it prints its first progress line, and return
    (exit status, stdout, stderr, run folder). Every process it started must be gone by then."""
    process, seen = start_run(name, argv, runs_dir)
    children = descendants(process.pid)
    assert process.poll() is None, f"the run ended before the Ctrl-C: {''.join(seen)}{process.stderr.read()}"
    process.send_signal(signal.SIGINT)
    result = finish_run(process, seen, runs_dir)
    assert_gone(children)
    return result


def kill_after_first_checkpoint(name: str, argv: list[str], runs_dir) -> str:
    """Start a script, SIGKILL it as soon as its first checkpoint is in its run folder (no handler
    runs, as after an out-of-memory kill), and return the run folder."""
    process = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "cleanrl_style", f"{name}.py"), *argv, "--runs-dir", str(runs_dir)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    try:
        while not glob.glob(os.path.join(str(runs_dir), "*", "checkpoint.pt")):
            assert process.poll() is None, f"the run ended before its first checkpoint: {process.stderr.read()}"
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.02)
    finally:
        process.kill()
        process.wait()
    (run_dir,) = glob.glob(os.path.join(str(runs_dir), "*"))
    assert not os.path.exists(os.path.join(run_dir, "completed.json")), "the run finished before the kill"
    return run_dir


# tags that several episodes ending on one vector step log at the same step
SAME_STEP_TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/epsilon"}


def assert_curves_continue(run_dir: str, episodes: int) -> None:
    """After a resume the run has one event file whose every scalar is logged once per step, in
    increasing order (per episode for the episode-ending tags), and one return per episode."""
    events = read_events(run_dir)
    for tag in events.Tags()["scalars"]:
        steps = [event.step for event in events.Scalars(tag)]
        if tag in SAME_STEP_TAGS:
            assert steps == sorted(steps), tag
        else:
            assert all(a < b for a, b in zip(steps, steps[1:])), (tag, steps)
    assert len(events.Scalars("charts/episodic_return")) == episodes
    assert len(events.Tensors("hyperparameters/text_summary")) == 1


def assert_resume_goes_on_as_the_uninterrupted_run(script, make_args, runs_dir, total: int, checkpoint_at: int,
                                                   model_key: str, exact: bool, stop_flag: str = "--total-timesteps") -> None:
    """Run `total` steps at once, and `checkpoint_at` steps (a budget of `stop_flag` "--total-timesteps", or a
    pause, "--pause-at-step") then resumed up to `total`
    (`make_args(runs_dir, *flags)` builds the args of a ChoiceEnv run). Where `exact` (an episode ended, or the
    envs had just reset, at the checkpoint), the resumed run is the uninterrupted one: the same
    returns and the same weights. Otherwise the episodes finished by the checkpoint are kept and
    the interrupted ones dropped. Either way the curves continue and the run is marked done."""
    whole = script.main(make_args(runs_dir / "whole"))
    first = script.main(make_args(runs_dir / "part", stop_flag, str(checkpoint_at)))
    assert first["terminated"] == (stop_flag == "--pause-at-step")
    state, path = read_checkpoint(first["run_dir"], script.SCRIPT.name)
    assert state["global_step"] == first["global_step"] >= checkpoint_at and path.endswith("checkpoint.pt")
    rest = script.main(make_args(runs_dir / "part", "--resume", first["run_dir"]))
    assert rest["run_dir"] == first["run_dir"] and rest["resumed_at_step"] == first["global_step"]
    assert rest["global_step"] == whole["global_step"] >= total
    if exact:
        assert rest["episode_returns"] == whole["episode_returns"]
        for a, b in zip(rest["objects"][model_key].parameters(), whole["objects"][model_key].parameters()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    else:  # the first episodes that end after the resume are whole new ones, in every env at once
        assert rest["episode_returns"][:first["episodes"]] == first["episode_returns"]
        num_envs = make_args(runs_dir / "whole").num_envs
        assert rest["episode_steps"][first["episodes"]] == first["global_step"] + ChoiceEnv.LENGTH * num_envs
    assert_curves_continue(rest["run_dir"], rest["episodes"])
    assert_marked_completed(rest)
    resumed, _ = read_checkpoint(rest["run_dir"], script.SCRIPT.name)  # the resumed run's own checkpoint reads back
    assert resumed["global_step"] == rest["global_step"]


def resume(name: str, argv: list[str], from_shell: bool) -> None:
    """Run `argv` (a --resume) from the shell, or in this process through the script's own command line
    and main (eager: the same update, without a compile that the run would pay for here)."""
    if from_shell:
        result = run_from_shell(name, *argv, timeout=300)
        assert result.returncode == 0, result.stderr
    else:
        script = importlib.import_module(f"cleanrl_style.{name}")
        script.main(*script.cli([*argv, "--no-compile"]))


def assert_a_killed_run_resumes(name: str, argv: list[str], runs_dir, total: int, from_shell: bool = True) -> None:
    """SIGKILL a run after its first checkpoint and resume it from the shell (or with `from_shell`
    False in this process, where the shell's part is another test's): it ends at `total` steps,
    marked done, with its curves continuing."""
    run_dir = kill_after_first_checkpoint(name, argv, runs_dir)
    resume(name, [*argv, "--resume", run_dir, "--runs-dir", str(runs_dir)], from_shell)
    with open(os.path.join(run_dir, "completed.json")) as f:
        summary = json.load(f)
    assert summary["global_step"] >= total and summary["resumed_at_step"] < total
    assert_curves_continue(run_dir, summary["episodes"])


def assert_a_bad_checkpoint_falls_back_or_is_refused(script, make_args, runs_dir, capsys) -> None:
    """A truncated checkpoint is reported in one line and the one before it used; a tampered one
    (a pickled call) is refused without running it; one of an older format (unnumbered, as before
    checkpoints had one) is refused by --resume in one line."""
    first = script.main(make_args(runs_dir))
    path = os.path.join(first["run_dir"], "checkpoint.pt")
    assert os.path.exists(path + ".previous"), "make_args must give a run of two checkpoints or more"
    unnumbered = read_checkpoint(first["run_dir"], script.SCRIPT.name)[0]
    assert unnumbered.pop("format") == CHECKPOINT_FORMAT
    capsys.readouterr()
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    state, used = read_checkpoint(first["run_dir"], script.SCRIPT.name)
    assert used == path + ".previous" and state["global_step"] < first["global_step"]
    (line,) = capsys.readouterr().err.strip().splitlines()
    prog = os.path.basename(script.__file__)
    assert line.startswith(f"{prog}: {path} cannot be read (") and line.endswith("using the checkpoint before it")
    marker = runs_dir / "code-ran"
    torch.save({"script": prog, "payload": RunsCode(str(marker))}, path + ".previous")
    with pytest.raises(CheckpointError, match="cannot be read .*no checkpoint before it"):
        read_checkpoint(first["run_dir"], script.SCRIPT.name)
    assert not marker.exists()
    torch.save(unnumbered, path)
    assert_cli_error(script, ["--resume", first["run_dir"]],
                     f"{path} was written by an older version of {prog} (checkpoint format 1, this one reads "
                     f"{CHECKPOINT_FORMAT}) and cannot be resumed", capsys)


@contextlib.contextmanager
def tensorboard_server(logdir, timeout: float = 60):
    """The real TensorBoard over `logdir`, on a free port of 127.0.0.1 (its own Python reader);
    yields `query(path, body=None)`, which GETs a data endpoint (POSTs `body` as JSON) and returns
    its JSON; the server is stopped, and gone, at the end."""
    log = open(os.path.join(str(logdir), "..", "tensorboard.log"), "w+")
    process = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "tensorboard"), "--logdir", str(logdir),
                                "--host", "127.0.0.1", "--port", "0", "--load_fast=false", "--reload_interval", "1"],
                               stdout=log, stderr=log, text=True)
    try:
        deadline, url = time.monotonic() + timeout, None
        while url is None:
            assert process.poll() is None and time.monotonic() < deadline, open(log.name).read()
            time.sleep(0.1)
            found = re.search(r"at (http://127\.0\.0\.1:\d+)/", open(log.name).read())
            url = found and found.group(1)

        def query(path: str, body: dict | None = None):
            data = None if body is None else json.dumps(body).encode()
            request = urllib.request.Request(url + path, data=data, headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=30) as response:
                return json.loads(response.read())

        yield query
    finally:
        process.kill()
        process.wait()
        log.close()


def assert_marked_completed(summary: dict) -> None:
    """A finished run's completed.json (which a sweep skips runs by) agrees with what the run wrote
    elsewhere on its own: its returns are the TensorBoard file's episodic returns, its last-100 and
    best 100-episode means are those of these returns, its step is its last checkpoint's, its final
    return the HParams metric's; and it is `summary`, the run's own account."""
    with open(os.path.join(summary["run_dir"], "completed.json")) as f:
        marked = json.load(f)
    events = read_events(summary["run_dir"])
    logged = events.Scalars("charts/episodic_return")
    returns = np.array([event.value for event in logged])
    assert marked["episodes"] == len(returns) > 0 and marked["episode_returns"] == pytest.approx(returns)
    assert marked["episode_steps"] == [event.step for event in logged]
    window = min(100, len(returns))
    means = np.convolve(returns, np.ones(window) / window, mode="valid")
    assert marked["mean_recent_return"] == pytest.approx(returns[-100:].mean(), rel=1e-6)
    assert marked["best_recent_return"] == pytest.approx(means.max(), rel=1e-6)
    assert marked["best_recent_return_episode"] == int(np.argmax(means >= means.max() - 1e-6 * abs(means.max()))) + window
    assert [event.value for event in events.Scalars("hparams/final_return")] == pytest.approx([marked["mean_recent_return"]])
    if marked["checkpoint"]:
        assert read_file(marked["checkpoint"])["global_step"] == marked["global_step"]
    assert marked["interrupted"] is False and marked["terminated"] is False and marked["failure"] is None
    assert {key: value for key, value in summary.items() if key != "objects"} == marked
    assert not os.path.exists(os.path.join(summary["run_dir"], "completed.json.partial"))


def assert_presets_are_valid(script, prefix: str) -> None:
    """Every preset passes the script's checks, names its runs after its key, and says whether it
    is the report's both in its field (which the sweeps read) and in its description (the help)."""
    for name, preset in script.PRESETS.items():
        script.check(preset.args)
        assert preset.description and preset.args.exp_name == f"{prefix}-{name}"
        assert preset.from_report != preset.description.startswith("beyond the report"), name


def assert_bars_below_every_measured_seed(case: str, best_mean_bar: float, full_episodes_bar: int) -> None:
    """A learning test's bars lie below every one of seeds 1-20 as benchmarks/learning_bars.py
    measured them for its case ('ddqn:cartpole', ...)."""
    with open(os.path.join(ROOT, "benchmarks", "results", "learning_bars.json")) as f:
        measured = json.load(f)[case]["seeds"]
    assert len(measured) == 20
    assert min(s["best_recent_return"] for s in measured.values()) >= best_mean_bar
    assert min(s["full_length_episodes"] for s in measured.values()) >= full_episodes_bar


def assert_cartpole_learned(summary: dict, best_mean_bar: float, full_episodes_bar: int) -> None:
    """A CartPole run's best 100-episode mean and its count of 500-step episodes reach the bars."""
    full_length = sum(ret >= 500 for ret in summary["episode_returns"])
    assert summary["best_recent_return"] >= best_mean_bar, summary["best_recent_return"]
    assert full_length >= full_episodes_bar, full_length


def assert_seed_determines_run(script, make_args, model_key: str) -> None:
    """Two runs with one seed give identical returns and weights; another seed gives other returns."""
    first, second, other = (script.main(make_args(seed)) for seed in ("3", "3", "4"))
    assert first["episode_returns"] == second["episode_returns"]
    for a, b in zip(first["objects"][model_key].parameters(), second["objects"][model_key].parameters()):
        assert torch.equal(a, b)
    assert first["episode_returns"] != other["episode_returns"]


def assert_split_runs_as_sync(script, make_args, model_key: str) -> None:
    """--vector-mode split (half the envs in a helper process) gives the run of --vector-mode sync, bit
    for bit: the same returns and weights; the helper is gone at the end."""
    sync, split = (script.main(make_args(mode)) for mode in ("sync", "split"))
    assert sync["episode_returns"] == split["episode_returns"] and len(sync["episode_returns"]) >= 2
    for a, b in zip(sync["objects"][model_key].parameters(), split["objects"][model_key].parameters()):
        assert torch.equal(a, b)
    assert_gone(descendants(os.getpid()))


def assert_pipeline_hands_over_serial_rollouts(script, args, agent, obs_dim: int, *action_dims) -> None:
    """With the weights held fixed, --pipeline's collector process hands over the rollouts that
    the serial collection fills, field by field (wall clocks aside), with the same collector state
    and equal returns and advantages; only the weights' version differs: one update behind after
    the first rollout."""
    seed = np.random.SeedSequence(args.seed)
    make_collector = lambda acting_agent, part: script.Collector(  # noqa: E731
        part.args, args.runs_dir, script.NumpyPolicy(acting_agent, part.acting_seed), obs_dim)
    make_rollout = functools.partial(script.Rollout.zeros, args.update_timesteps // args.num_envs, args.num_envs,
                                     obs_dim, *action_dims)
    parts = split_run(args, None, seed, 1)
    serial, pipeline = (source(make_collector, make_rollout, agent, parts) for source in (Serial, Pipeline))
    try:
        for version in range(3):
            (expected, expected_report), (handed, handed_report) = serial.next_rollout(), pipeline.next_rollout()
            for field in dataclasses.fields(expected):
                if field.name != "ended_at":
                    np.testing.assert_array_equal(getattr(handed, field.name), getattr(expected, field.name),
                                                  err_msg=field.name)
            np.testing.assert_equal(handed_report["state"], expected_report["state"])
            assert expected.real.any() and not expected.real.all()  # episodes ended inside the rollouts
            assert (expected_report["policy_version"], handed_report["policy_version"]) == (version, max(version - 1, 0))
            for a, b in zip(script.returns_and_advantages(expected, expected.last_values, args),
                            script.returns_and_advantages(handed, handed.last_values, args)):
                np.testing.assert_array_equal(a, b)
            serial.publish(agent, version + 1)
            pipeline.publish(agent, version + 1)
    finally:
        serial.close(False)
        pipeline.close(False)


def write_returns(run_dir, returns, steps, episode_seconds=None, **summary_fields):
    """A hand-built finished run: its episodic returns at `steps` in a TensorBoard file, and a
    completed.json with 12.5 wall seconds, `episode_seconds` if given, and `summary_fields`."""
    writer = SummaryWriter(run_dir)
    for ret, step in zip(returns, steps):
        writer.add_scalar(runfolder.RETURN_TAG, ret, step)
    writer.close()
    summary = {"global_step": int(steps[-1]), "seconds": 12.5, **summary_fields}
    if episode_seconds is not None:
        summary["episode_seconds"] = list(episode_seconds)
    with open(os.path.join(run_dir, "completed.json"), "w") as f:
        json.dump(summary, f)


def cli_args(script, argv: list[str]):
    """The Args that the script's command line makes of `argv` (the preset's name left out)."""
    return script.cli(argv)[0]


def own_process_group() -> None:
    default_sigint()
    os.setpgrp()


def terminate_run(name: str, argv: list[str], runs_dir, signals: int = 1, group: bool = False):
    """Start a script, send it SIGTERM (`signals` times, a moment apart) once it prints its first
    progress line, as a scheduler does before its SIGKILL, and return (exit status, stderr, run
    folder). With `group` the signal goes to every process of the run (its process group, as
    Slurm and systemd send it), else to the script alone (as Kubernetes and `kill` do). Every
    process it started must be gone by then."""
    process, seen = start_run(name, argv, runs_dir, own_process_group if group else default_sigint)
    children = descendants(process.pid)
    for _ in range(signals):
        if group:
            os.killpg(process.pid, signal.SIGTERM)
        else:
            process.send_signal(signal.SIGTERM)
        time.sleep(0.02)
    returncode, _, err, run_dir = finish_run(process, seen, runs_dir)
    assert_gone(children)
    return returncode, err, run_dir


def assert_a_terminated_run_resumes_where_it_stopped(name: str, argv: list[str], runs_dir, more: int,
                                                    signals: int = 1, group: bool = False,
                                                    from_shell: bool = True) -> None:
    """SIGTERM a run whose checkpoints are far apart: it finishes its vector step (PPO: its rollout
    and update), writes a checkpoint at that step, says in one line where it stopped, which
    checkpoint holds it and how to resume, and exits 143 unfinished, every process gone. Resumed
    from the shell with the command it printed (or, with `from_shell` False, in this process), it
    starts at that step (none lost) and goes on for `more` steps."""
    before = shared_memory_entries()
    returncode, err, run_dir = terminate_run(name, [*argv, "--checkpoint-frequency", "1000000000"], runs_dir, signals,
                                             group)
    assert returncode == 143 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    found = re.fullmatch(r"terminated \(SIGTERM\) at step (\d+); the checkpoint is (\S+); resume with: "
                         rf"python cleanrl_style/{name}\.py --resume (\S+)", line)
    assert found and found.group(2) == os.path.join(run_dir, "checkpoint.pt") and found.group(3) == run_dir, line
    state, _ = read_checkpoint(run_dir, f"{name}.py")
    stopped_at = int(found.group(1))
    assert state["global_step"] == stopped_at > 0 and not os.path.exists(os.path.join(run_dir, "completed.json"))
    assert shared_memory_entries() <= before
    resume(name, ["--resume", run_dir, "--total-timesteps", str(stopped_at + more)], from_shell)
    summary = read_completed(run_dir)
    assert summary["resumed_at_step"] == stopped_at and summary["global_step"] >= stopped_at + more
    assert_curves_continue(run_dir, summary["episodes"])


def file_size_limit(limit: int):
    """For Popen's preexec_fn: no file the run writes may grow past `limit` bytes, as on a full disk
    (a write past it fails with EFBIG instead of the kernel's SIGXFSZ killing the process)."""

    def preexec() -> None:
        default_sigint()
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def assert_a_full_disk_stops_the_run_keeping_the_checkpoint_before(name: str, argv: list[str], runs_dir,
                                                                  limit: int, from_shell: bool = True) -> None:
    """Run a script whose checkpoints grow, with files limited to `limit` bytes, so that a later
    checkpoint cannot be written: the run stops in one line naming the step and the checkpoint kept,
    with no partial file left, exit status 1 and every process gone; the kept checkpoint resumes
    (from the shell, or with `from_shell` False in this process: see `resume`)."""
    process = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "cleanrl_style", f"{name}.py"), *argv, "--runs-dir", str(runs_dir)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=file_size_limit(limit))
    _, err = process.communicate(timeout=300)
    (run_dir,) = glob.glob(os.path.join(str(runs_dir), "*"))
    assert process.returncode == 1 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    path = os.path.join(run_dir, "checkpoint.pt")
    assert re.fullmatch(rf"cannot write a checkpoint at step \d+ \(File too large\); the last checkpoint, "
                        rf"{re.escape(path)}, is kept", line), line
    assert not glob.glob(os.path.join(run_dir, "*.partial")) and not os.path.exists(os.path.join(run_dir, "completed.json"))
    assert_gone(processes_mentioning(str(runs_dir)))  # the collector and the env processes too
    kept, _ = read_checkpoint(run_dir, f"{name}.py")
    resume(name, ["--resume", run_dir], from_shell)
    assert read_completed(run_dir)["resumed_at_step"] == kept["global_step"]
