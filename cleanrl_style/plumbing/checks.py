"""The checks that refuse bad input before anything starts: each raises ValueError with the
one line the user sees (`cli.refusals` turns it into exit status 2), naming the flag."""

from __future__ import annotations

import os

import gymnasium as gym
import torch

from cleanrl_style.plumbing.checkpoints import as_flag


def require_at_least_one(args, *names: str) -> None:
    for name in names:
        if getattr(args, name) < 1:
            raise ValueError(f"{as_flag(name)} must be at least 1, got {getattr(args, name)}")


def require_positive(args, *names: str) -> None:
    """Each of the fields `names` is above 0 (or None, where None means the option is off)."""
    for name in names:
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            raise ValueError(f"{as_flag(name)} must be positive, got {getattr(args, name)}")


def require_unit_interval(args, *names: str) -> None:
    """Each of the fields `names` lies in [0, 1] (or is None, the option off)."""
    for name in names:
        if getattr(args, name) is not None and not 0 <= getattr(args, name) <= 1:
            raise ValueError(f"{as_flag(name)} must lie in [0, 1], got {getattr(args, name)}")


def require_at_most(args, limit: str, *names: str) -> None:
    """None of the fields `names` exceeds the field `limit`."""
    for name in names:
        if getattr(args, name) > getattr(args, limit):
            raise ValueError(f"{as_flag(name)} ({getattr(args, name)}) cannot exceed {as_flag(limit)} ({getattr(args, limit)})")


def require_dividing(args, total: str, *names: str) -> None:
    """Each of the fields `names` divides the field `total`."""
    for name in names:
        if getattr(args, total) % getattr(args, name):
            raise ValueError(f"{as_flag(name)} ({getattr(args, name)}) must divide {as_flag(total)} ({getattr(args, total)})")


def require_not_negative(args, *names: str) -> None:
    """None of the fields `names` is below 0; the refusal names them all."""
    if any(getattr(args, name) < 0 for name in names):
        flags = [as_flag(name) for name in names]
        listed = ", ".join(flags[:-1]) + " and " + flags[-1] if len(flags) > 1 else flags[0]
        raise ValueError(f"{listed} cannot be negative")


def check_run_flags(args) -> None:
    """The flags every script has beside its hyperparameters; the budgets (total_timesteps and, where
    the Args have it, total_episodes) only where the run trains (no --load-model)."""
    require_at_least_one(args, "num_envs", "torch_threads")
    if not args.load_model:
        require_at_least_one(args, *[name for name in ("total_timesteps", "total_episodes") if hasattr(args, name)])
    require_not_negative(args, "eval_episodes", "checkpoint_frequency")
    require_not_negative(args, "pause_at_step")
    if not 0 <= args.seed < 2**31:
        raise ValueError(f"--seed must lie in [0, 2**31), got {args.seed}")
    if args.resume and args.load_model:
        raise ValueError("--resume continues a training run: not with --load-model")
    if args.cuda and not torch.cuda.is_available():
        raise ValueError("--cuda: torch sees no CUDA device here; --no-cuda trains on the CPU")


def check_script_args(args, script) -> tuple[gym.Space, gym.Space]:
    """The checks of every script (`script` a cli.Script): the run flags, the env and its action
    space, the vector mode, the runs folder; return the env's observation and action spaces."""
    check_run_flags(args)
    spaces = check_env(args.env_id, script.action_space, script.needs)
    check_vector_mode(args)
    check_runs_dir(args.runs_dir)
    return spaces


def check_runs_dir(path: str, flag: str = "--runs-dir") -> None:
    """Raise ValueError unless the folder `path` (given by `flag`) exists or can be made, and can be written."""
    try:
        os.makedirs(path, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"{flag} {path} is a file, not a folder") from None
    except OSError as error:
        raise ValueError(f"{flag} {path}: cannot make the folder ({error.strerror})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the folder is not writable")


def check_memory(needed_bytes: int, flags: str) -> None:
    """Raise ValueError where the storage that `flags` size would not fit in the memory this
    machine has available (an estimate made before anything is allocated)."""
    try:
        with open("/proc/meminfo") as f:
            available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if needed_bytes > available:
        raise ValueError(f"{flags} need about {needed_bytes / 2**30:.1f} GiB of memory; "
                         f"this machine has {available / 2**30:.1f} GiB available")


def check_env(env_id: str, action_space_type: type, needs: str) -> tuple[gym.Space, gym.Space]:
    """Raise ValueError unless env_id names a registered environment whose action space is of
    `action_space_type` (else the refusal begins with `needs`); return its observation and action spaces."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id '{env_id}' (not in gymnasium's registry)")
    try:
        env = gym.make(env_id)
    except gym.error.Error as error:  # a registered env whose dependency is missing
        raise ValueError(f"cannot make '{env_id}': {error}") from None
    observation_space, action_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(action_space, action_space_type):
        raise ValueError(needs.format(env_id=env_id, action_space=action_space))
    return observation_space, action_space


def check_vector_mode(args) -> None:
    """Raise ValueError where the vector mode cannot run this env or these flags."""
    if args.vector_mode in ("native", "envpool") and args.capture_video:
        raise ValueError(f"--capture-video needs --vector-mode sync, async or split, not {args.vector_mode}")
    if args.vector_mode == "native" and gym.spec(args.env_id).vector_entry_point is None:
        raise ValueError(f"gymnasium has no native vector env for '{args.env_id}' (CartPole-v1 has one); "
                         "use --vector-mode sync, async, split or envpool")
    if args.vector_mode == "envpool":
        try:
            import envpool
        except ImportError:
            raise ValueError('--vector-mode envpool needs EnvPool: pip install -e ".[envpool]"') from None
        if args.env_id not in envpool.list_all_envs():
            raise ValueError(f"EnvPool has no '{args.env_id}'; use --vector-mode sync or async")
