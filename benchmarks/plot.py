"""Figures and a table of a sweep run by reproduce.py, from its TensorBoard event files.

    python benchmarks/plot.py --sweeps report bipedalwalker-full   # -> benchmarks/results/report/

One PNG per figure of the report: the mean episodic return over seeds with a +/-1 std band,
against the episode for DDQN (as the report plots it) and environment steps for PPO. A
variation's figure (a preset named <best>-<change>) also draws the best setting faintly, and its
title names the hyperparameter that differs. Where the sweep has a -fast preset, one figure per
env puts it beside the report's best, against environment steps and against wall seconds.
table.md and table.csv: per preset, the final return (the mean of the last 100 episodes of each
seed; mean +/- std over seeds), the steps, the episodes, the wall time, and the wall seconds until
the 100-episode mean first reached the env's solved level (CartPole 475, LunarLander 200,
BipedalWalker 300).
"""

from __future__ import annotations

import csv
import dataclasses
import os
from dataclasses import dataclass, field

import numpy as np
import tyro

from cleanrl_style.plumbing.runfolder import Run
from common import (RECORDS_DIR, RUNS_DIR, SCRIPTS_DIR, evaluation_means, fail, final_return, iqm, iqm_interval,
                    load_sweeps, make_folder, probability_of_improvement, script_presets, seconds_to_reach,
                    trailing_mean)

X_BY_SCRIPT = {"ddqn": "episode", "ppo": "steps", "ppo_continuous": "steps"}
TITLES = {"ddqn": "DDQN", "ppo": "PPO", "ppo_continuous": "PPO (continuous)"}
# the 100-episode mean that counts as solving an env, for the table's time to reach it
SOLVED = {"CartPole-v1": 475.0, "LunarLander-v3": 200.0, "BipedalWalker-v3": 300.0}


@dataclass
class Config:
    sweeps: list[str] = field(default_factory=lambda: ["report"])
    """the sweeps' names, as given to reproduce.py (a preset found in two is taken from the first)"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps (runs/ at the top of the repository)"""
    records_root: str = RECORDS_DIR
    """the sweeps' records (reproduce.py --records-root), read for seeds without a run folder under --runs-root"""
    output: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "report")
    """where the PNGs and the table go"""
    smooth: int = 20
    """each seed's returns are averaged over this many episodes before the mean over seeds"""
    final_window: int = 100
    """the final return is the mean of this many last episodes"""
    scripts_dir: str = SCRIPTS_DIR
    """the folder of the scripts (for their presets' hyperparameters)"""


def curve(runs: list[Run], x: str, smooth: int, points: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, mean, std) over seeds of the smoothed returns. x='episode': episode numbers up to the
    shortest seed's count; x='steps' or 'seconds': a common grid up to the shortest seed's end,
    each seed's smoothed curve interpolated onto it."""
    runs = [run for run in runs if len(run.returns)]
    if not runs:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    smoothed = [trailing_mean(run.returns, smooth) for run in runs]
    if x == "episode":
        length = min(len(s) for s in smoothed)
        values = np.stack([s[:length] for s in smoothed])
        grid = np.arange(1, length + 1)
    else:
        positions = [run.steps if x == "steps" else run.seconds for run in runs]
        end = min(p[-1] for p in positions)
        grid = np.linspace(max(p[0] for p in positions), end, points)
        values = np.stack([np.interp(grid, p, s) for p, s in zip(positions, smoothed)])
    return grid, values.mean(0), values.std(0)


def best_of(preset: str, presets: list[str]) -> str | None:
    """The setting a preset varies: the longest other preset whose name plus '-' begins it."""
    parents = [p for p in presets if p != preset and preset.startswith(p + "-")]
    return max(parents, key=len) if parents else None


def changes(args, best_args) -> dict[str, tuple]:
    """The hyperparameters in which two presets differ: {field: (value, best's value)}."""
    return {f.name: (getattr(args, f.name), getattr(best_args, f.name)) for f in dataclasses.fields(args)
            if f.name != "exp_name" and getattr(args, f.name) != getattr(best_args, f.name)}


def describe(found: dict[str, tuple]) -> str:
    return ", ".join(f"{name}={value} (best: {best})" for name, (value, best) in found.items())


def draw(ax, runs: list[Run], x: str, smooth: int, label: str, faint: bool = False, color=None) -> None:
    grid, mean, std = curve(runs, x, smooth)
    alpha = 0.35 if faint else 1.0
    (line,) = ax.plot(grid, mean, label=f"{label} ({len(runs)} seeds)", alpha=alpha, color=color,
                      linewidth=1.0 if faint else 1.5)
    ax.fill_between(grid, mean - std, mean + std, color=line.get_color(), alpha=0.08 if faint else 0.2, linewidth=0)


X_LABELS = {"episode": "episode", "steps": "environment steps", "seconds": "wall seconds"}


def figures(runs: dict[tuple[str, str], list[Run]], config: Config) -> list[str]:
    """Draw every figure of the sweep into config.output; return the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(config.output, exist_ok=True)
    written = []
    scripts = sorted({script for script, _ in runs})
    for script in scripts:
        presets = script_presets(script, config.scripts_dir)
        mine = [preset for s, preset in runs if s == script]
        x = X_BY_SCRIPT[script]
        for preset in mine:
            if preset.endswith("-fast"):
                continue
            args = presets[preset].args
            best = best_of(preset, list(presets))
            fig, ax = plt.subplots(figsize=(7, 4.2))
            if best is not None:
                if (script, best) in runs:
                    draw(ax, runs[(script, best)], x, config.smooth, f"{best} (best)", faint=True, color="gray")
                title = f"{TITLES[script]} {args.env_id}: {describe(changes(args, presets[best].args))}"
            else:
                title = f"{TITLES[script]} {args.env_id}: the report's best setting"
            draw(ax, runs[(script, preset)], x, config.smooth, preset)
            ax.set(title=title, xlabel=X_LABELS[x], ylabel=f"episodic return (mean of {config.smooth}), mean +/- std")
            ax.title.set_fontsize(9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
            written.append(save(fig, config.output, f"{script}_{preset}.png"))
        for preset in mine:
            best = best_of(preset, list(presets))
            if not preset.endswith("-fast") or (script, best) not in runs:
                continue
            fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
            for ax, x_fast in zip(axes, ("steps", "seconds")):
                draw(ax, runs[(script, best)], x_fast, config.smooth, f"{best} (report)")
                draw(ax, runs[(script, preset)], x_fast, config.smooth, preset)
                ax.set(xlabel=X_LABELS[x_fast])
                ax.grid(alpha=0.3)
            axes[0].set_ylabel(f"episodic return (mean of {config.smooth}), mean +/- std")
            axes[0].legend(fontsize=8)
            fig.suptitle(f"{TITLES[script]} {presets[preset].args.env_id}: {preset} beside the report's {best}", fontsize=10)
            written.append(save(fig, config.output, f"{script}_{preset}.png"))
        plt.close("all")
    return written


def aggregate_figures(runs: dict[tuple[str, str], list[Run]], config: Config) -> list[str]:
    """One figure per env: every setting's final return as its seeds' IQM with the 95% stratified
    bootstrap interval, the report's best settings marked; return the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_env: dict[str, list[tuple[str, str]]] = {}
    for script, preset in sorted(runs):
        by_env.setdefault(script_presets(script, config.scripts_dir)[preset].args.env_id, []).append((script, preset))
    written = []
    for env_id, keys in by_env.items():
        fig, ax = plt.subplots(figsize=(7.5, 0.45 * len(keys) + 1.4))
        for y, (script, preset) in enumerate(keys):
            finals = [final_return(run, config.final_window) for run in runs[(script, preset)]]
            low, high = iqm_interval(finals)
            centre = float(iqm(finals))
            best = best_of(preset, list(script_presets(script, config.scripts_dir))) is None
            ax.errorbar(centre, y, xerr=[[centre - low], [high - centre]], fmt="o", capsize=3,
                        color="black" if best else "tab:blue")
        ax.set_yticks(range(len(keys)), [f"{s}:{p} ({len(runs[(s, p)])})" for s, p in keys], fontsize=8)
        ax.invert_yaxis()
        ax.set(xlabel=f"final return (last {config.final_window} episodes): IQM over seeds, 95% bootstrap interval",
               title=f"{env_id}: every setting (seeds in brackets; black: a best setting)")
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.3, axis="x")
        written.append(save(fig, config.output, f"aggregate_{env_id}.png"))
        plt.close(fig)
    return written


def save(fig, folder: str, name: str) -> str:
    path = os.path.join(folder, name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# rl-baselines3-zoo's published figures for the -fast presets' algorithm and env: the mean +/- std
# of the deterministic evaluation of the final policy, and the steps it trained for
ZOO = {("ppo", "lunarlander-fast"): "242 +/- 32 (PPO, 1e6 steps)",
       ("ppo_continuous", "bipedalwalker-fast"): "288 +/- 2 (PPO, 5e6 steps)",
       ("ddqn", "lunarlander-fast"): "154 +/- 79 (DQN, 1e5 steps)"}


def table(runs: dict[tuple[str, str], list[Run]], config: Config) -> list[dict]:
    """One row per preset: seeds, final return (mean +/- std over seeds, and each seed's with its
    best 100-episode mean as the script wrote it; the interquartile mean with its 95%
    stratified-bootstrap interval; for a variation, the probability that one of its seeds beats
    one of its best setting's), the deterministic evaluation's return where the runs
    evaluated (mean over seeds of each seed's mean), rl-baselines3-zoo's figure for the -fast
    presets, steps, episodes, wall seconds, SPS (the scripts' own, where they wrote it), and the
    wall seconds at which the 100-episode mean first reached the env's SOLVED level (the mean
    over the seeds that reached it, and how many did)."""
    rows = []
    for (script, preset), seeds in sorted(runs.items()):
        finals = [final_return(run, config.final_window) for run in seeds]
        low, high = iqm_interval(finals)
        best = best_of(preset, list(script_presets(script, config.scripts_dir)))
        best_finals = [final_return(run, config.final_window) for run in runs.get((script, best), [])]
        evaluated = evaluation_means(seeds)
        seconds = [run.summary.get("seconds", float("nan")) for run in seeds]
        sps = [run.summary["sps"] for run in seeds if "sps" in run.summary]
        env_id = script_presets(script, config.scripts_dir)[preset].args.env_id
        level = SOLVED.get(env_id)
        reached = [] if level is None else [
            s for run in seeds if (s := seconds_to_reach(run.returns, run.seconds, level)) is not None]
        rows.append({
            "script": script, "preset": preset, "env_id": env_id, "seeds": len(seeds),
            "final_return_mean": round(float(np.mean(finals)), 1), "final_return_std": round(float(np.std(finals)), 1),
            "final_returns_by_seed": " ".join(f"{v:.1f}" for v in finals),
            "best_means_by_seed": " ".join(f"{run.summary['best_recent_return']:.1f}" for run in seeds
                                           if "best_recent_return" in run.summary),
            "final_return_iqm": round(float(iqm(finals)), 1), "iqm_low": round(low, 1), "iqm_high": round(high, 1),
            "p_improvement_over_best": round(probability_of_improvement(finals, best_finals), 2) if best_finals else "",
            "eval_return_mean": round(float(np.mean(evaluated)), 1) if evaluated else "",
            "eval_return_std": round(float(np.std(evaluated)), 1) if evaluated else "",
            "seeds_evaluated": len(evaluated), "eval_returns_by_seed": " ".join(f"{v:.1f}" for v in evaluated),
            "zoo": ZOO.get((script, preset), ""),
            "steps": int(np.mean([run.summary.get("global_step", run.steps[-1] if len(run.steps) else 0) for run in seeds])),
            "episodes": int(np.mean([len(run.returns) for run in seeds])),
            "wall_seconds": round(float(np.mean(seconds)), 1), "sps": int(np.mean(sps)) if sps else "",
            "solved_at": SOLVED.get(env_id, ""), "seeds_solved": len(reached),
            "seconds_to_solve": round(float(np.mean(reached)), 1) if reached else "",
        })
    return rows


def solved_text(row: dict) -> str:
    if row["solved_at"] == "":
        return "-"
    reached = f"{row['seconds_to_solve']:.0f} s" if row["seeds_solved"] else "never"
    return f"{row['solved_at']:g}: {reached} ({row['seeds_solved']}/{row['seeds']} seeds)"


def eval_text(row: dict) -> str:
    if row["eval_return_mean"] == "":  # a sweep run with --eval-episodes 0, or of an earlier build
        return "not evaluated"
    return f"{row['eval_return_mean']:.1f} +/- {row['eval_return_std']:.1f} ({row['seeds_evaluated']} seeds)"


def write_table(rows: list[dict], folder: str) -> list[str]:
    os.makedirs(folder, exist_ok=True)
    csv_path, md_path = os.path.join(folder, "table.csv"), os.path.join(folder, "table.md")
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["script"])
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| script | preset | env | seeds | final return (last 100 episodes) | IQM [95% interval] | P(beats best) "
             "| evaluation return | rl-baselines3-zoo | steps | episodes | wall s | SPS | s to reach the solved level |",
             "|-|-|-|-|-|-|-|-|-|-|-|-|-|-|"]
    lines += [f"| {r['script']} | {r['preset']} | {r['env_id']} | {r['seeds']} | "
              f"{r['final_return_mean']:.1f} +/- {r['final_return_std']:.1f} | "
              f"{r['final_return_iqm']:.1f} [{r['iqm_low']:.1f}, {r['iqm_high']:.1f}] | "
              f"{r['p_improvement_over_best'] if r['p_improvement_over_best'] != '' else '-'} | {eval_text(r)} | "
              f"{r['zoo'] or '-'} | {r['steps']} | {r['episodes']} | "
              f"{r['wall_seconds']:.0f} | {r['sps'] if r['sps'] != '' else '-'} | {solved_text(r)} |" for r in rows]
    with open(md_path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return [md_path, csv_path]


def main(config: Config) -> list[str]:
    runs = load_sweeps(config.runs_root, config.sweeps, config.records_root)
    if not runs:
        fail("plot.py", f"no finished runs of {', '.join(config.sweeps)} under {config.runs_root} "
                        f"or in {config.records_root}")
    make_folder("plot.py", config.output, "--output")
    written = figures(runs, config) + aggregate_figures(runs, config) + write_table(table(runs, config), config.output)
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main(tyro.cli(Config))
