"""Where an evaluation's mean loses its points: each seed's final evaluation, episode by episode.

    cd benchmarks
    ../.venv/bin/python eval_episodes.py --folders results/records/compiled-bipedalwalker/ppo_continuous/bipedalwalker-fast \\
        results/tuning/ppo-continuous-bipedalwalker-tuned/confirm/tune-bw-tuned-confirm-trial-2/ppo_continuous/bipedalwalker-fast \\
        --bar 200 --output results/eval_episodes/bipedalwalker

A run's record (reproduce.py --records-root) keeps the returns of its final policy's deterministic
episodes. A mean over 10 or 20 of them hides two different things: how well the policy does when
it does not fail, and how often it fails. BipedalWalker shows why it matters: a walker that falls
gets -100 and loses the rest of the course, so one fall in 20 episodes takes about 18 from a mean
of 305. For each folder of records (one preset of one sweep) the table gives, per seed, the
episodes, how many ended below --bar, the mean, and the mean and lowest of the episodes at or above
the bar; then, over every folder, the share of episodes below the bar and the chance, at that
share, that --episodes episodes in a row all end at or above it (a target of a mean of 300 on each
of 5 seeds of 20 episodes, with walking episodes near 305, needs all 100 to). Writes
<output>.md and <output>.json.
"""

from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass, field

import numpy as np
import tyro

from common import RECORD_SUFFIX, fail, read_record

@dataclass
class Config:
    folders: list[str] = field(default_factory=list)
    """folders of records, each <sweep>/<script>/<preset>/ holding seed-<k>.npz"""
    bar: float = 200.0
    """an episode below this return counts as failed (BipedalWalker: a fall's -100 leaves it far below)"""
    episodes: int = 100
    """the run of episodes that must all end at or above the bar (5 seeds x 20 evaluation episodes)"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "eval_episodes", "episodes")
    """where <output>.md and <output>.json go"""


def seed_row(seed: int, returns: np.ndarray, bar: float) -> dict:
    """One seed's evaluation: its episodes, how many fell below the bar, its mean, and the mean and
    the lowest of the episodes at or above the bar (None if none reached it)."""
    kept = returns[returns >= bar]
    return {"seed": seed, "episodes": int(len(returns)), "below": int(len(returns) - len(kept)),
            "mean": float(returns.mean()), "kept_mean": float(kept.mean()) if len(kept) else None,
            "kept_lowest": float(kept.min()) if len(kept) else None}


def read_folder(folder: str, bar: float) -> list[dict]:
    """The rows of one folder's evaluated records, in seed order."""
    seeds = {int(os.path.basename(path)[len("seed-"):-len(RECORD_SUFFIX)]): path
             for path in glob.glob(os.path.join(glob.escape(folder), "seed-*" + RECORD_SUFFIX))}
    evaluations = {seed: read_record(seeds[seed]).summary.get("eval_returns") for seed in sorted(seeds)}
    return [seed_row(seed, np.asarray(returns, dtype=np.float64), bar) for seed, returns in evaluations.items() if returns]


def pooled(rows: list[dict], episodes: int) -> dict:
    """Over every seed: the episodes, the share below the bar, the seeds with none below, and the
    chance that `episodes` episodes at that share all end at or above the bar."""
    total, below = sum(row["episodes"] for row in rows), sum(row["below"] for row in rows)
    share = below / total
    return {"seeds": len(rows), "seeds_without": sum(row["below"] == 0 for row in rows), "episodes": total,
            "below": below, "share": share, "all_kept_chance": (1.0 - share) ** episodes}


def number(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def label(folder: str) -> str:
    """'<sweep> <preset>' from a folder <sweep>/<script>/<preset>."""
    parts = os.path.normpath(folder).split(os.sep)
    return f"{parts[-3]} {parts[-1]}" if len(parts) >= 3 else folder


def table(groups: dict[str, list[dict]], every: dict, config: Config) -> str:
    lines = ["# Final evaluations, episode by episode", "",
             f"Episodes below {config.bar:g} count as failed; 'kept' are those at or above it.", "",
             "| records | seed | episodes | below | mean | kept mean | kept lowest |", "|-|-|-|-|-|-|-|"]
    for name, rows in groups.items():
        for row in rows:
            lines.append(f"| {name} | {row['seed']} | {row['episodes']} | {row['below']} | {number(row['mean'])} | "
                         f"{number(row['kept_mean'])} | {number(row['kept_lowest'])} |")
    lines += ["", f"Over {every['seeds']} seeds: {every['below']} of {every['episodes']} episodes below "
                  f"{config.bar:g} ({every['share']:.1%}); {every['seeds_without']} of {every['seeds']} seeds "
                  f"with none. At that share, {config.episodes} episodes all end at or above it with a chance "
                  f"of {every['all_kept_chance']:.2g}.", ""]
    return "\n".join(lines)


def main(config: Config) -> int:
    if not config.folders:
        fail("eval_episodes.py", "--folders needs at least one folder of records")
    if config.episodes < 1:
        fail("eval_episodes.py", f"--episodes must be at least 1, got {config.episodes}")
    groups = {}
    for folder in config.folders:
        rows = read_folder(folder, config.bar)
        if not rows:
            fail("eval_episodes.py", f"{folder} holds no evaluated records (seed-<k>{RECORD_SUFFIX})")
        groups[label(folder)] = rows
    every = pooled([row for rows in groups.values() for row in rows], config.episodes)
    text = table(groups, every, config)
    os.makedirs(os.path.dirname(os.path.abspath(config.output)), exist_ok=True)
    with open(config.output + ".md", "w") as f:
        f.write(text)
    with open(config.output + ".json", "w") as f:
        json.dump({"bar": config.bar, "episodes": config.episodes, "folders": groups,
                   "pooled": every}, f, indent=1)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Config)))
