import importlib
import importlib.util
import os
import signal

import pytest
import torch._dynamo.config

from cleanrl_style.plumbing.gradients import GradientStep
from helpers import register_test_envs

DEFAULT_LEARNING_SEEDS = "1"
# The scripts and sweeps that a test starts as processes take their default update, but not
# compiled by inductor (TORCH_COMPILE_DISABLE: torch.func's gradient of the same loss, run as
# written): they are about what a process does (signals, checkpoints, resumes, sweeps), not its
# compile, which would cost each of them seconds. The tests of the compiled update compare it with
# the eager one in this process; those that start a compiled process ask for it (the fixture
# compiled_processes). This process, and a pytest-xdist worker that inherits the variable, compile
# where a test asks: torch read its config before the variable was set, or is told here.
torch._dynamo.config.disable = False
os.environ["TORCH_COMPILE_DISABLE"] = "1"


def pytest_addoption(parser):
    parser.addoption(
        "--learning-seeds", default=os.environ.get("LEARNING_TEST_SEEDS", DEFAULT_LEARNING_SEEDS),
        help="seeds of the learning tests, e.g. '11,12,13': each learning test runs once per seed and every seed "
             f"must pass (default: $LEARNING_TEST_SEEDS or {DEFAULT_LEARNING_SEEDS})",
    )


def learning_seeds(config) -> list[int]:
    text = config.getoption("learning_seeds")
    try:
        seeds = [int(seed) for seed in text.replace(",", " ").split()]
    except ValueError:
        raise pytest.UsageError(f"--learning-seeds takes integers such as '11,12,13', got '{text}'") from None
    if not seeds or min(seeds) < 0:
        raise pytest.UsageError(f"--learning-seeds needs one or more seeds of 0 or more, got '{text}'")
    return seeds


# what the dev extra installs that the tests import (module: package): a broken install fails the
# suite in one line, never a skip
DEV_MODULES = {"xdist": "pytest-xdist", "scipy": "scipy", "matplotlib": "matplotlib", "optuna": "optuna", "ray": "ray",
               "envpool": "envpool"}


def missing_dev_modules() -> list[str]:
    return [package for module, package in DEV_MODULES.items() if importlib.util.find_spec(module) is None]


def pytest_configure(config):
    learning_seeds(config)  # bad seeds stop the run with one line before any test
    missing = missing_dev_modules()
    if missing:
        raise pytest.UsageError(f"the dev extra is not installed: no {', '.join(missing)} "
                                '(make test installs it; or pip install -e ".[dev]")')


def pytest_generate_tests(metafunc):
    if "learning_seed" in metafunc.fixturenames:
        seeds = learning_seeds(metafunc.config)
        metafunc.parametrize("learning_seed", seeds, ids=[f"seed-{seed}" for seed in seeds])


@pytest.fixture
def compiled_processes(monkeypatch):
    """The processes this test starts compile their update with inductor, as a user's run does."""
    monkeypatch.delenv("TORCH_COMPILE_DISABLE")


@pytest.fixture(autouse=True)
def sigterm_handler_kept():
    """A run in this process installs its SIGTERM and SIGINT handlers and puts the ones before back at its end;
    one that a test leaves unfinished must not keep it for the tests after."""
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    yield
    signal.signal(signal.SIGTERM, before[0])
    signal.signal(signal.SIGINT, before[1])


@pytest.fixture(autouse=True)
def eager_update_unless_compiled(request, monkeypatch):
    """In this process, runs and steps take the eager update unless the test is marked `compiled`: most
    tests are about what a run does, not how its gradient is computed, and the eager update takes the
    same steps (the compiled tests compare them) without a compile for every setting a test builds.
    Scripts run as subprocesses keep their default, the compiled update."""
    if request.node.get_closest_marker("compiled") is None:
        init = GradientStep.__init__
        monkeypatch.setattr(GradientStep, "__init__",
                            lambda self, *arguments, compile=False, **keywords: init(self, *arguments, compile=False,
                                                                                     **keywords))


def script(name: str):
    """cleanrl_style.<name>, with the test envs registered (a forked process inherits them)."""
    register_test_envs()
    return importlib.import_module(f"cleanrl_style.{name}")


@pytest.fixture(scope="session")
def ddqn():
    return script("ddqn")


@pytest.fixture(scope="session")
def ppo():
    return script("ppo")


@pytest.fixture(scope="session")
def ppo_continuous():
    return script("ppo_continuous")
