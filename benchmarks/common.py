"""Helpers shared by the benchmarks: load a single-file script as a module, summarise runs."""

from __future__ import annotations

import functools
import importlib.util
import itertools
import os
import sys
from types import ModuleType

import numpy as np

_fresh_count = itertools.count()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS_DIR = os.path.join(ROOT, "cleanrl_style")
RUNS_DIR = os.path.join(ROOT, "runs")  # the sweeps' home, wherever the benchmarks are started from


def load_script(name: str, fresh: bool = False, directory: str = SCRIPTS_DIR) -> ModuleType:
    """Import cleanrl_style/<name>.py (the scripts are files, not a package); `fresh` gives a
    module object of its own that a benchmark may patch, and is implied by another directory."""
    fresh = fresh or os.path.abspath(directory) != SCRIPTS_DIR
    if name in sys.modules and not fresh:
        return sys.modules[name]
    # a fresh module is registered under a name of its own: dataclasses look their module up
    module_name = f"{name}__fresh{next(_fresh_count)}" if fresh else name
    spec = importlib.util.spec_from_file_location(module_name, os.path.join(directory, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


@functools.lru_cache(maxsize=None)
def script_presets(name: str, directory: str = SCRIPTS_DIR) -> dict:
    """The PRESETS of <directory>/<name>.py, {name: Preset(description, args, from_report)}, imported once."""
    return load_script(name, fresh=True, directory=directory).PRESETS


def seconds_to_reach(returns: list[float], seconds: list[float], threshold: float, window: int = 100) -> float | None:
    """Wall seconds at the first episode where the mean of the last `window` returns reaches
    `threshold` (None if it never does); fewer than `window` episodes never count."""
    if len(returns) < window:
        return None
    means = np.convolve(returns, np.ones(window) / window, mode="valid")
    hits = np.flatnonzero(means >= threshold)
    return float(seconds[hits[0] + window - 1]) if len(hits) else None
