"""Screenshots of TensorBoard over a sweep, taken in a real browser: the HPARAMS tab (every run of
the sweep in one table, its hyperparameters and metrics) and the SCALARS tab filtered to the
episodic returns (training and evaluation) of every run.

    python benchmarks/screenshots.py --sweep ddqn-lunarlander-full   # -> results/screenshots/*.png

Starts `tensorboard` on a free port of 127.0.0.1 over runs/<sweep>, waits until it serves every
run's HParams session, points headless Chromium (Debian's `chromium` package) at each page with
a virtual-time budget for TensorBoard's scripts to draw, and stops the server. Needs no display.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass

import tyro

from cleanrl_style.plumbing.runfolder import COMPLETED
from common import RUNS_DIR, fail, make_folder

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "screenshots")
PAGES = {"hparams": "#hparams", "scalars": "#scalars&tagFilter=episodic_return%24"}


@dataclass
class Config:
    sweep: str = "ddqn-lunarlander-full"
    """the sweep whose runs TensorBoard shows, as given to reproduce.py"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps (runs/ at the top of the repository)"""
    output: str = RESULTS
    """where the PNGs go"""
    browser: str = "chromium"
    """the headless browser to run"""
    width: int = 2000
    """the window's width in pixels"""
    height: int = 1000
    """the window's height in pixels"""
    wait_ms: int = 30000
    """the virtual time the page gets to load and draw before the shot"""


def start_tensorboard(logdir: str, log) -> tuple[subprocess.Popen, str]:
    """A TensorBoard over `logdir` on a free port of 127.0.0.1, and its address once it listens."""
    process = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "tensorboard"), "--logdir", logdir,
                                "--host", "127.0.0.1", "--port", "0", "--load_fast=false", "--reload_interval", "1"],
                               stdout=log, stderr=log, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        found = re.search(r"at (http://127\.0\.0\.1:\d+)/", open(log.name).read())
        if found:
            return process, found.group(1)
        time.sleep(0.2)
    process.kill()
    fail("screenshots.py", f"tensorboard did not start: {open(log.name).read().strip()[-300:]}")


def wait_for_sessions(url: str, count: int, timeout: float = 120) -> None:
    """Until the server serves `count` HParams sessions (it reads the event files in the background)."""
    body = json.dumps({"experimentName": "", "allowedStatuses": ["STATUS_UNKNOWN", "STATUS_SUCCESS"],
                       "colParams": [], "startIndex": 0, "sliceSize": 1000}).encode()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        request = urllib.request.Request(url + "/data/plugin/hparams/session_groups", data=body,
                                         headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(request, timeout=30) as response:
            if len(json.loads(response.read())["sessionGroups"]) >= count:
                return
        time.sleep(1)


def shoot(config: Config, url: str, path: str) -> None:
    with tempfile.TemporaryDirectory() as profile:  # a fresh profile: no state from another run
        subprocess.run([config.browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
                        "--hide-scrollbars", f"--window-size={config.width},{config.height}",
                        f"--virtual-time-budget={config.wait_ms}", f"--screenshot={path}", url],
                       check=True, capture_output=True, timeout=180)


def main(config: Config) -> list[str]:
    if shutil.which(config.browser) is None:
        fail("screenshots.py", f"no '{config.browser}' on the PATH (Debian: apt-get install chromium)")
    logdir = os.path.join(config.runs_root, config.sweep)
    runs = [folder for folder, _, files in os.walk(logdir) if COMPLETED in files]
    if not runs:
        fail("screenshots.py", f"no finished runs of {config.sweep} under {config.runs_root}")
    make_folder("screenshots.py", config.output, "--output")
    written = []
    with tempfile.NamedTemporaryFile("w+", suffix=".log") as log:
        server, url = start_tensorboard(logdir, log)
        try:
            wait_for_sessions(url, len(runs))
            for name, fragment in PAGES.items():
                path = os.path.join(config.output, f"tensorboard_{name}.png")
                shoot(config, f"{url}/{fragment}", path)
                written.append(path)
        finally:
            server.kill()
            server.wait()
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main(tyro.cli(Config))
