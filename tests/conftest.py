import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import load_script  # noqa: E402
from helpers import register_test_envs  # noqa: E402

DEFAULT_LEARNING_SEEDS = "1"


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


def pytest_configure(config):
    learning_seeds(config)  # bad seeds stop the run with one line before any test


def pytest_generate_tests(metafunc):
    if "learning_seed" in metafunc.fixturenames:
        seeds = learning_seeds(metafunc.config)
        metafunc.parametrize("learning_seed", seeds, ids=[f"seed-{seed}" for seed in seeds])


@pytest.fixture(scope="session")
def ddqn():
    register_test_envs()
    return load_script("ddqn")


@pytest.fixture(scope="session")
def ppo():
    register_test_envs()
    return load_script("ppo")


@pytest.fixture(scope="session")
def ppo_continuous():
    register_test_envs()
    return load_script("ppo_continuous")
