"""tests/conftest.py: the suite refuses to run without the dev extra, naming what is missing."""

import subprocess
import sys

import pytest

import conftest
from helpers import ROOT


def test_every_dev_module_is_installed_and_a_missing_one_is_named(monkeypatch):
    assert conftest.missing_dev_modules() == []
    monkeypatch.setitem(conftest.DEV_MODULES, "no_such_module_for_the_test", "no-such-package")
    assert conftest.missing_dev_modules() == ["no-such-package"]


@pytest.mark.slow  # a process of its own, which imports torch
def test_the_suite_stops_in_one_line_without_the_dev_extra():
    # optuna hidden from a pytest run of one test file: it stops before collecting anything
    hide = f"import importlib.util, sys; real = importlib.util.find_spec; importlib.util.find_spec = " \
           f"lambda name, *a: None if name == 'optuna' else real(name, *a); import pytest; " \
           f"sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', 'tests/test_checks.py']))"
    result = subprocess.run([sys.executable, "-c", hide], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 4  # pytest's usage error
    assert "the dev extra is not installed: no optuna" in result.stderr + result.stdout
    assert "Traceback" not in result.stderr
