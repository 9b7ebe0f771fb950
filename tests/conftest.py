import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import load_script  # noqa: E402
from helpers import register_counting_env  # noqa: E402


@pytest.fixture(scope="session")
def ddqn():
    register_counting_env()
    return load_script("ddqn")


@pytest.fixture(scope="session")
def ppo():
    register_counting_env()
    return load_script("ppo")


@pytest.fixture(scope="session")
def ppo_continuous():
    return load_script("ppo_continuous")
