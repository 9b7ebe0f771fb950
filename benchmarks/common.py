"""Helpers shared by the benchmarks: load a single-file script as a module, summarise runs."""

from __future__ import annotations

import importlib.util
import os
import sys
from types import ModuleType

import numpy as np

SCRIPTS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "cleanrl_style")


def load_script(name: str) -> ModuleType:
    """Import cleanrl_style/<name>.py (the scripts are files, not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, os.path.join(SCRIPTS_DIR, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def seconds_to_reach(returns: list[float], seconds: list[float], threshold: float, window: int = 100) -> float | None:
    """Wall seconds at the first episode where the mean of the last `window` returns reaches
    `threshold` (None if it never does); fewer than `window` episodes never count."""
    if len(returns) < window:
        return None
    means = np.convolve(returns, np.ones(window) / window, mode="valid")
    hits = np.flatnonzero(means >= threshold)
    return float(seconds[hits[0] + window - 1]) if len(hits) else None
