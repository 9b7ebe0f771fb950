"""The scripts of another commit against the scripts here, on one machine: the same --help for
every preset, the same TensorBoard scalars and final weights for a seed, serial and pipelined,
and the other commit's checkpoints and saved models resumed and loaded here as they are there.

    python benchmarks/same_as_before.py                       # against 27e9028, the scripts before the package
    python benchmarks/same_as_before.py --commit HEAD~3 --output /tmp/check

The other commit's cleanrl_style/ is taken out of git (`git archive`) into a temporary folder and
its scripts run from there as files, each run a subprocess of one torch thread. Wall-clock
scalars (SPS, the phase shares, the HParams seconds and SPS) differ between any two runs and are
left out. DDQN's pipelined learner takes its gradient steps in an order the machine decides, so
its pipelined case acts at random (epsilon 1) and compares what that fixes: every episode.
Writes <output>.md; exits 1 where anything differs.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass

import torch
import tyro

from cleanrl_style.plumbing.runfolder import EVAL_FILE, MODEL_SUFFIX, read_events

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("ddqn", "ppo", "ppo_continuous")
CLOCK_TAGS = {"charts/SPS", "charts/time_env", "charts/time_act", "charts/time_update", "hparams/sps", "hparams/seconds"}
EPISODE_TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/episodic_return_by_episode",
                "charts/epsilon"}
# (script, flags, tags compared: None for every tag but the wall-clock ones)
RUNS = [
    ("ddqn", ["cartpole", "--total-timesteps", "3000"], None),
    ("ddqn", ["cartpole", "--pipeline", "--total-timesteps", "3000", "--start-e", "1", "--end-e", "1"], EPISODE_TAGS),
    ("ppo", ["lunarlander", "--total-timesteps", "2700"], None),
    ("ppo", ["lunarlander", "--pipeline", "--total-timesteps", "2700"], None),
    ("ppo", ["lunarlander-fast", "--total-timesteps", "6144", "--norm-obs"], None),
    ("ppo_continuous", ["bipedalwalker", "--total-timesteps", "6000", "--update-timesteps", "2000"], None),
    ("ppo_continuous", ["bipedalwalker", "--pipeline", "--total-timesteps", "6000", "--update-timesteps", "2000"], None),
    ("ppo_continuous", ["bipedalwalker-fast", "--total-timesteps", "6144", "--update-timesteps", "2048",
                        "--num-minibatches", "4"], None),
]
# (script, flags of the other commit's run, its steps when resumed here and there)
RESUMES = [
    ("ddqn", ["cartpole", "--total-timesteps", "2000"], 3000),
    ("ppo", ["lunarlander", "--total-timesteps", "1800"], 2700),
    ("ppo", ["lunarlander-fast", "--total-timesteps", "4096", "--norm-obs"], 8192),
    ("ppo_continuous", ["bipedalwalker", "--total-timesteps", "4000", "--update-timesteps", "2000"], 6000),
    ("ppo_continuous", ["bipedalwalker-fast", "--total-timesteps", "4096", "--update-timesteps", "2048",
                        "--num-minibatches", "4"], 8192),
]
HELP_DRIVER = """
import contextlib, importlib.util, io, json, sys
spec = importlib.util.spec_from_file_location("script", sys.argv[1])
script = importlib.util.module_from_spec(spec)
sys.modules["script"] = script
spec.loader.exec_module(script)
texts = {}
for preset in [None, *script.PRESETS]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        script.cli(([preset] if preset else []) + ["--help"])
    texts[preset or ""] = out.getvalue()
print(json.dumps(texts))
"""


@dataclass
class Config:
    commit: str = "27e9028"
    """the commit whose scripts are compared with these (default: the last one before the package)"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "same_as_before")
    """path prefix of the Markdown report"""


def export_scripts(commit: str, folder: str) -> str:
    """The commit's cleanrl_style/ under `folder`; its path."""
    archive = subprocess.run(["git", "archive", commit, "cleanrl_style"], cwd=ROOT, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(folder, filter="data")
    return os.path.join(folder, "cleanrl_style")


def environment() -> dict:
    # wide and plain, so that tyro formats --help alike in both; one thread, as the sweeps run
    return {**os.environ, "COLUMNS": "120", "TERM": "dumb", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run(scripts_dir: str, script: str, flags: list[str], runs_dir: str) -> str:
    """Run a script to its end; return its run folder (the one new folder in runs_dir)."""
    before = set(os.listdir(runs_dir)) if os.path.isdir(runs_dir) else set()
    result = subprocess.run([sys.executable, os.path.join(scripts_dir, f"{script}.py"), *flags, "--runs-dir", runs_dir,
                             "--seed", "3", "--save-model", "--torch-threads", "1"],
                            capture_output=True, text=True, env=environment(), cwd=ROOT)
    if result.returncode:
        raise RuntimeError(f"{script}.py {' '.join(flags)} in {scripts_dir} failed:\n{result.stderr[-2000:]}")
    (new,) = set(os.listdir(runs_dir)) - before
    return os.path.join(runs_dir, new)


def scalars(run_dir: str, tags: set[str] | None) -> dict[str, list[tuple[int, float]]]:
    events = read_events(run_dir)
    chosen = [tag for tag in events.Tags()["scalars"] if tag not in CLOCK_TAGS and (tags is None or tag in tags)]
    return {tag: [(event.step, event.value) for event in events.Scalars(tag)] for tag in chosen}


def tables(run_dir: str) -> tuple[str, dict]:
    """The hyperparameter table's text and the HParams dashboard's values of a run."""
    from google.protobuf.json_format import MessageToDict
    from tensorboard.plugins.hparams import plugin_data_pb2

    events = read_events(run_dir)
    text = events.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    data = plugin_data_pb2.HParamsPluginData.FromString(
        events.SummaryMetadata("_hparams_/session_start_info").plugin_data.content)
    return text, MessageToDict(data.session_start_info)["hparams"]


def weights(run_dir: str) -> dict[str, torch.Tensor]:
    (model,) = [name for name in os.listdir(run_dir) if name.endswith(MODEL_SUFFIX)]
    saved = torch.load(os.path.join(run_dir, model), weights_only=True)
    networks = {key: value for key, value in saved.items() if isinstance(value, dict) and key != "obs_rms"}
    return {f"{key}.{name}": tensor for key, network in networks.items() for name, tensor in network.items()}


def differences(old: str, new: str, tags: set[str] | None, compare_weights: bool) -> list[str]:
    """What differs between two run folders: a tag's (step, value) series, or a weight."""
    found = []
    a, b = scalars(old, tags), scalars(new, tags)
    if set(a) != set(b):
        found.append(f"tags only there: {sorted(set(a) - set(b))}, only here: {sorted(set(b) - set(a))}")
    found += [f"{tag}: {len(a[tag])} vs {len(b[tag])} events" if len(a[tag]) != len(b[tag]) else f"{tag} differs"
              for tag in sorted(set(a) & set(b)) if a[tag] != b[tag]]
    if not any(a.values()):
        found.append("no scalars compared")
    # the runs folders differ, one per side
    (text_a, hparams_a), (text_b, hparams_b) = tables(old), tables(new)
    text_a, text_b = (text.replace(os.path.dirname(run_dir), "RUNS") for text, run_dir in ((text_a, old), (text_b, new)))
    hparams_a.pop("runs_dir", None), hparams_b.pop("runs_dir", None)
    found += ["the hyperparameter table differs"] * (text_a != text_b) + ["the HParams differ"] * (hparams_a != hparams_b)
    if compare_weights:
        wa, wb = weights(old), weights(new)
        found += [f"weight {name} differs" for name in sorted(wa) if name not in wb or not torch.equal(wa[name], wb[name])]
    return found


def compare_help(old_dir: str) -> list[tuple[str, str, str]]:
    rows = []
    for script in SCRIPTS:
        texts = []
        for folder in (old_dir, os.path.join(ROOT, "cleanrl_style")):
            result = subprocess.run([sys.executable, "-c", HELP_DRIVER, os.path.join(folder, f"{script}.py")],
                                    capture_output=True, text=True, env=environment(), cwd=ROOT, check=True)
            texts.append(json.loads(result.stdout))
        old, new = texts
        differing = [preset or "(none)" for preset in old if old[preset] != new.get(preset)]
        if set(new) != set(old):
            differing.append(f"presets {sorted(set(old) ^ set(new))}")
        rows.append((f"{script}.py --help", f"{len(old)} presets (and none)", ", ".join(differing) or "same bytes"))
    return rows


def main(config: Config) -> int:
    started = time.perf_counter()
    scratch = tempfile.mkdtemp(prefix="same-as-before-")
    try:
        old_dir = export_scripts(config.commit, scratch)
        here = os.path.join(ROOT, "cleanrl_style")
        rows = compare_help(old_dir)
        for script, flags, tags in RUNS:
            old = run(old_dir, script, flags, os.path.join(scratch, "old"))
            new = run(here, script, flags, os.path.join(scratch, "new"))
            found = differences(old, new, tags, compare_weights=tags is None)
            what = "episodes" if tags else "scalars and weights"
            rows.append((f"{script}.py {' '.join(flags)}", what, "; ".join(found) or "same"))
        for case, (script, flags, total) in enumerate(RESUMES):
            first = run(old_dir, script, flags, os.path.join(scratch, "first"))
            resumed = {}
            for name, folder in (("old", old_dir), ("new", here)):
                copy = os.path.join(scratch, f"resumed-{name}", os.path.basename(first))
                shutil.copytree(first, copy)
                result = subprocess.run([sys.executable, os.path.join(folder, f"{script}.py"), "--resume", copy,
                                         "--total-timesteps", str(total)], capture_output=True, text=True,
                                        env=environment(), cwd=ROOT)
                if result.returncode:
                    raise RuntimeError(f"resuming with {folder}/{script}.py failed:\n{result.stderr[-2000:]}")
                resumed[name] = copy
            found = differences(resumed["old"], resumed["new"], None, compare_weights=True)
            rows.append((f"{script}.py: {config.commit}'s checkpoint at {flags[flags.index('--total-timesteps') + 1]} "
                         f"steps resumed to {total}", "scalars and weights", "; ".join(found) or "same"))
            returns = {}
            for name, folder in (("old", old_dir), ("new", here)):
                model = os.path.join(first, next(n for n in os.listdir(first) if n.endswith(MODEL_SUFFIX)))
                runs_dir = os.path.join(scratch, f"eval-{name}-{case}")
                result = subprocess.run([sys.executable, os.path.join(folder, f"{script}.py"), flags[0], *flags[1:],
                                         "--load-model", model, "--eval-episodes", "3", "--runs-dir", runs_dir],
                                        capture_output=True, text=True, env=environment(), cwd=ROOT)
                if result.returncode:
                    raise RuntimeError(f"--load-model with {folder}/{script}.py failed:\n{result.stderr[-2000:]}")
                (run_dir,) = os.listdir(runs_dir)
                with open(os.path.join(runs_dir, run_dir, EVAL_FILE)) as f:
                    returns[name] = json.load(f)["returns"]
            same = returns["old"] == returns["new"]
            rows.append((f"{script}.py --load-model {config.commit}'s model", "3 greedy episodes",
                         "same returns" if same else f"{returns['old']} vs {returns['new']}"))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    failed = [row for row in rows if not row[2].startswith("same")]
    lines = [f"The scripts of {config.commit} against these, seed 3, one torch thread (benchmarks/same_as_before.py). "
             "Wall-clock scalars are left out; DDQN's pipelined case acts at random and compares its episodes.", "",
             "| check | compared | result |", "|-|-|-|", *[f"| {a} | {b} | {c} |" for a, b, c in rows], "",
             f"{len(rows) - len(failed)} of {len(rows)} checks the same, in {time.perf_counter() - started:.0f} s."]
    os.makedirs(os.path.dirname(os.path.abspath(config.output)), exist_ok=True)
    with open(config.output + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Config)))
