"""The report's claims beside what a sweep measured, each with a verdict: REPRODUCTION.md.

    python benchmarks/claims.py --sweeps report        # -> benchmarks/results/report/REPRODUCTION.md

Each claim is a metric computed per seed and a test that decides it:
- against the best setting: the claim names a direction (lower, higher). The statistic is the
  difference of the interquartile means (IQM) over seeds, with its 95% percentile interval from
  a stratified bootstrap (each setting's seeds resampled with replacement, 10,000 times; Agarwal
  et al., NeurIPS 2021). The claim is reproduced when the whole interval lies in the claimed
  direction from 0, not reproduced when it lies the other way, and inconclusive when it holds 0
  or the seeds are too few (below). The row also gives the probability of improvement, P(a seed
  of the variation beats a seed of the best setting);
- against zero (a trend): the same with the interval of the seeds' IQM;
- too few seeds: whatever its interval, a difference is inconclusive when the seeds could not
  support it even if every one of them agreed. The smallest one-sided p-value of an exact test
  (the permutation test of two settings' seeds, 1 / C(n + m, n); the sign-flip test of one
  setting's seeds against 0, 1 / 2^n) must be at most 0.025, the tail of the 95% interval: two
  settings need 4 seeds each (or 3 against 5), one setting against 0 needs 6;
- against a range (a level such as "close to 200"): the mean over seeds inside the range, or not;
- a spread ("higher variance"): the std over seeds at least 1.5x the best's (reproduced), at
  most 1/1.5x (not reproduced), or in between (inconclusive), with as many seeds as a
  difference of two settings needs (above).
- more seeds: an interval claim (against the best, or against zero) still inconclusive gets the
  next block of 5 seeds, up to most_seeds(), and every look at it uses the 1 - 2 * TAIL / looks
  interval (Bonferroni over the looks it may take; see look_tail); levels and spreads read seeds 1-5.
A claim whose presets the sweep has not finished reads "not run".
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import tyro

from cleanrl_style.plumbing.runfolder import Run
from common import (RECORDS_DIR, RUNS_DIR, difference_interval, fail, final_return, iqm, iqm_interval, iqm_text,
                    load_sweep, load_sweeps, make_folder, mean_std, probability_of_improvement, trailing_mean)

REPORT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "report")


# --- per-seed metrics --------------------------------------------------------------------------


def episodes_mean(first: int, last: int) -> Callable[[Run], float]:
    """Mean return of episodes first..last (counted from 1)."""
    return lambda run: float(np.mean(run.returns[first - 1:last]))


def episodes_std(first: int, last: int) -> Callable[[Run], float]:
    """Std of the returns of episodes first..last, the seed's own spread."""
    return lambda run: float(np.std(run.returns[first - 1:last]))


def last_episodes_std(run: Run) -> float:
    """Std of the last 100 episodes' returns."""
    return float(np.std(run.returns[-100:]))


def shortfall_after_solving(run: Run, top: float = 500.0) -> float:
    """Mean of (top - return) over the episodes after the first that reached `top`: how deep
    and how often the run dips once it has balanced for a whole episode (top if it never did)."""
    reached = np.flatnonzero(run.returns >= top)
    if not len(reached):
        return top
    later = run.returns[reached[0] + 1:]
    return float(np.mean(top - later)) if len(later) else 0.0


def late_slope(episodes: int = 200) -> Callable[[Run], float]:
    """Least-squares slope of the return over the last `episodes` episodes, per 100 episodes."""
    def slope(run: Run) -> float:
        y = run.returns[-episodes:]
        return float(np.polyfit(np.arange(len(y)), y, 1)[0] * 100)
    return slope


def mean_return_over_steps(run: Run) -> float:
    """The area under the return-against-steps curve per step: each episode's return weighted by
    the steps it took, so a run that learns sooner scores higher at the same final return (the
    measure of a claim about the speed of learning, once the runs go to their full length)."""
    lengths = np.diff(run.steps, prepend=0)
    return float(np.sum(run.returns * lengths) / run.steps[-1])


def mean_curve_peak(runs: list[Run], window: int = 100) -> float:
    """The highest point of the seeds' mean 100-episode average, episode by episode (up to the
    shortest seed; from the 100th episode on, as the first ones are averages of a few)."""
    length = min(len(run.returns) for run in runs)
    curve = np.mean([trailing_mean(run.returns[:length], window) for run in runs], axis=0)
    return float(np.max(curve[window - 1:] if length >= window else curve))  # full windows only


# --- tests -------------------------------------------------------------------------------------


# a 95% interval leaves 2.5% on each side: a one-sided claim needs an exact test that can reach it
TAIL = 0.025


def smallest_p(seeds: int, other: int | None = None) -> float:
    """The smallest one-sided p-value an exact test can reach with these seeds, all of them agreeing:
    the permutation test of `seeds` against `other` seeds (1 / C(seeds + other, seeds): only the one
    split of the pooled values as extreme as the observed one), or the sign-flip test of `seeds`
    values against 0 (1 / 2^seeds)."""
    if other is None:
        return 0.5 ** seeds
    return 1.0 / math.comb(seeds + other, seeds)


def too_few_seeds(seeds: int, other: int | None = None, tail: float = TAIL) -> str | None:
    """Why `seeds` (against `other`) cannot support a difference at the interval's level (`tail` on
    each side), or None."""
    p = smallest_p(seeds, other)
    if p <= tail:
        return None
    counts = f"{seeds} against {other} seeds" if other is not None else f"{seeds} seeds against 0"
    return f"too few seeds: {counts} reach at best p = {p:.4f} in an exact test, above {tail:g}"


# --- more seeds, where they can decide --------------------------------------------------------
# The rule was fixed before any seed past the fifth ran. A claim decided by an interval (against
# the best setting, or a trend against 0) is looked at after each block of BLOCK seeds, up to
# most_seeds(); at every look, the first included, its interval is the (1 - 2 * TAIL / looks)
# one (Bonferroni: the 5% error split evenly over the looks the claim may take), so that
# stopping at the first look that decides cannot make a verdict more likely than 5% with no
# effect there. A claim still inconclusive at a look before the last gets the next block.
# Levels and spreads (in_range, never_reaches, wider_spread, converges_tightly) are rules on an
# effect's size, not tests: they are decided on the first block alone.
BLOCK = 5


def most_seeds(script: str) -> int:
    """The most seeds a claim's settings get: 20 on CartPole and LunarLander, 10 on BipedalWalker,
    whose runs take 10 to 20 minutes each."""
    return 10 if script == "ppo_continuous" else 20


def look_tail(script: str) -> float:
    """The tail on each side of a sequential claim's interval, at every one of its looks."""
    return TAIL / (most_seeds(script) // BLOCK)


def against_best(values: list[float], best: list[float], direction: int, what: str,
                 tail: float = TAIL) -> tuple[str, str]:
    """(verdict, why) for 'the variation's metric is lower (direction -1) / higher (+1) than the best's',
    at the (1 - 2 * tail) interval."""
    low, high = difference_interval(values, best, confidence=1 - 2 * tail)
    why = (f"{what}: IQM {iqm_text(values)} against the best setting's {iqm_text(best)} (mean +/- std "
           f"{mean_std(values)} and {mean_std(best)}; seeds {len(values)} and {len(best)}); difference of IQMs "
           f"{iqm(values) - iqm(best):+.1f}, {level_text(tail)} interval [{low:+.1f}, {high:+.1f}]; probability of "
           f"improvement {probability_of_improvement(values, best):.2f}")
    return decide(direction, low, high, too_few_seeds(len(values), len(best), tail), why)


def against_zero(values: list[float], direction: int, what: str, tail: float = TAIL) -> tuple[str, str]:
    """(verdict, why) for 'the metric is below (direction -1) / above (+1) zero', at the (1 - 2 * tail) interval."""
    low, high = iqm_interval(values, confidence=1 - 2 * tail)
    why = (f"{what}: IQM {iqm_text(values)} (mean +/- std {mean_std(values)}) over {len(values)} seeds; "
           f"{level_text(tail)} interval [{low:+.1f}, {high:+.1f}]")
    return decide(direction, low, high, too_few_seeds(len(values), tail=tail), why)


def level_text(tail: float) -> str:
    return f"{100 * (1 - 2 * tail):g}%"


def decide(direction: int, low: float, high: float, too_few: str | None, why: str) -> tuple[str, str]:
    """The verdict of a 95% interval [low, high] for a claim that the statistic lies on the side
    `direction` of 0, with `why`: reproduced if all of the interval does, not reproduced if all of
    it lies on the other side, inconclusive if it holds 0 or the seeds are too few (`too_few` says
    why; the interval's own verdict is then given beside it)."""
    signed = sorted((direction * low, direction * high))
    verdict = "reproduced" if signed[0] > 0 else "not reproduced" if signed[1] < 0 else "inconclusive"
    return seed_rule(verdict, why, too_few, "the interval")


def seed_rule(verdict: str, why: str, too_few: str | None, judge: str) -> tuple[str, str]:
    """`verdict` where the seeds suffice; else inconclusive, with what `judge` alone would say."""
    if too_few is None:
        return verdict, why
    aside = f" ({judge} alone: {verdict})" if verdict != "inconclusive" else ""
    return "inconclusive", f"{why}; {too_few}{aside}"


def in_range(value: float, low: float, high: float, what: str) -> tuple[str, str]:
    verdict = "reproduced" if low <= value <= high else "not reproduced"
    return verdict, f"{what}: {value:.1f} (the claim holds within [{low:g}, {high:g}])"


def wider_spread(values: list[float], best: list[float], what: str) -> tuple[str, str]:
    ratio = float(np.std(values) / max(np.std(best), 1e-9))
    verdict = "reproduced" if ratio >= 1.5 else "not reproduced" if ratio <= 1 / 1.5 else "inconclusive"
    why = (f"std over seeds of {what}: {np.std(values):.1f} against the best setting's "
           f"{np.std(best):.1f} ({ratio:.2f}x; 1.5x or more reproduces, 1/1.5x or less refutes)")
    return seed_rule(verdict, why, too_few_seeds(len(values), len(best)), "the ratio")


# --- the claims --------------------------------------------------------------------------------


@dataclass
class Claim:
    """A sentence of the report about `preset` (beside `best`, where it compares), and how it is decided."""

    script: str
    preset: str
    text: str
    decide: Callable[[list[Run], list[Run] | None], tuple[str, str]]
    best: str | None = None
    notes: list[str] = field(default_factory=list)


def compare(metric: Callable[[Run], float], direction: int, what: str):
    """A sequential claim: the variation's metric against the best setting's, at the look's interval."""
    def test(runs: list[Run], best: list[Run], tail: float = TAIL) -> tuple[str, str]:
        return against_best([metric(r) for r in runs], [metric(r) for r in best], direction, what, tail)
    test.sequential = True
    return test


def trend(metric: Callable[[Run], float], direction: int, what: str):
    """A sequential claim: the metric against 0, at the look's interval."""
    def test(runs: list[Run], best: None, tail: float = TAIL) -> tuple[str, str]:
        return against_zero([metric(r) for r in runs], direction, what, tail)
    test.sequential = True
    return test


def never_reaches(level: float):
    def test(runs: list[Run], best: list[Run]) -> tuple[str, str]:
        peak, best_peak = mean_curve_peak(runs), mean_curve_peak(best)
        why = f"peak of the seeds' mean 100-episode average: {peak:.1f}; the best setting's: {best_peak:.1f}"
        if peak >= level:
            return "not reproduced", why
        return ("reproduced", why) if best_peak >= level else ("inconclusive", why + f" (neither reaches {level:g})")
    return test


def converges_tightly(runs: list[Run], best: list[Run], first: int, last: int, near: float = 450.0):
    """Less spread than the best setting over episodes first..last, and there near the top: a
    run that never learned is tight too, but not converged on the optimal policy."""
    level = float(np.mean([episodes_mean(first, last)(r) for r in runs]))
    verdict, why = compare(episodes_std(first, last), -1, f"each seed's std of the returns of episodes {first}-{last}")(runs, best)
    if level < near:
        return "not reproduced", f"mean return of episodes {first}-{last}: {level:.1f}, not near 500; " + why
    return verdict, why


# a claim about the speed of learning, on BipedalWalker's full 3e6 steps, where the final return
# tells where a run ends rather than how soon it got there
learns_sooner = compare(mean_return_over_steps, -1, "mean return over the run's steps (each episode weighted by its length)")

CLAIMS = [
    Claim("ddqn", "cartpole", "the dips shrink over the 500 episodes ((mean - std) trends upwards)",
          trend(lambda r: episodes_mean(401, 500)(r) - episodes_mean(201, 300)(r), +1,
                "mean return of episodes 401-500 minus that of episodes 201-300")),
    Claim("ddqn", "cartpole-buffer-3000", "capacity 3000: the dips are even larger than with 1000",
          compare(shortfall_after_solving, +1, "mean shortfall from 500 after the first 500-step episode"),
          best="cartpole"),
    Claim("ddqn", "cartpole-buffer-500", "capacity 500: worse performance towards the end of the 500 episodes",
          compare(episodes_mean(401, 500), -1, "mean return of episodes 401-500"), best="cartpole"),
    Claim("ddqn", "cartpole-train-freq-10",
          "f=10: after about episode 380 a very tight convergence on the optimal policy, minimal deviations",
          lambda runs, best: converges_tightly(runs, best, 381, 500), best="cartpole"),
    Claim("ddqn", "cartpole-train-freq-10", "f=10: judged by the last 120 episodes, the best performance",
          compare(episodes_mean(381, 500), +1, "mean return of episodes 381-500"), best="cartpole"),
    Claim("ddqn", "lunarlander", "from -200 to barely touching an average of 200",
          lambda runs, _: in_range(mean_curve_peak(runs), 170, 250, "peak of the seeds' mean 100-episode average")),
    Claim("ddqn", "lunarlander-buffer-5000", "capacity 5000: never reaches 200", never_reaches(200), best="lunarlander"),
    Claim("ddqn", "lunarlander-buffer-1000", "capacity 1000: poor performance, hovering above and below 0",
          lambda runs, _: in_range(float(np.mean([final_return(r) for r in runs])), -50, 50,
                                   "mean over seeds of the final return (last 100 episodes)")),
    Claim("ddqn", "lunarlander-train-freq-12", "f=12: worse overall performance",
          compare(episodes_mean(1, 1000), -1, "mean return of all 1000 episodes"), best="lunarlander"),
    Claim("ddqn", "lunarlander-train-freq-12", "f=12: trended downwards in the last 200 episodes",
          trend(late_slope(200), -1, "slope of the return over the last 200 episodes, per 100 episodes")),
    Claim("ppo", "lunarlander", "the best setting converges close to 200",
          lambda runs, _: in_range(float(np.mean([final_return(r) for r in runs])), 150, 250,
                                   "mean over seeds of the final return (last 100 episodes)")),
    Claim("ppo", "lunarlander-epochs-5", "K=5 converges close to 100 instead of 200 (higher K learns better)",
          compare(final_return, -1, "final return (last 100 episodes)"), best="lunarlander"),
    Claim("ppo", "lunarlander-epochs-5", "higher K is more stable: K=5 varies more",
          compare(last_episodes_std, +1, "each seed's std of its last 100 episodes' returns"), best="lunarlander"),
    Claim("ppo", "lunarlander-update-150", "updating every 150 steps is too frequent and jeopardises the final performance",
          compare(final_return, -1, "final return (last 100 episodes)"), best="lunarlander"),
    Claim("ppo", "lunarlander-update-6000", "updating every 6000 steps: a lower final mean",
          compare(final_return, -1, "final return (last 100 episodes)"), best="lunarlander"),
    Claim("ppo", "lunarlander-update-6000", "updating every 6000 steps: a higher variance",
          lambda runs, best: wider_spread([final_return(r) for r in runs], [final_return(r) for r in best],
                                          "the final return"), best="lunarlander"),
    Claim("ppo", "lunarlander-actor-lr-3e-3", "an actor lr of 3e-3, above the critic's 1e-3, is not beneficial",
          compare(final_return, -1, "final return (last 100 episodes)"), best="lunarlander"),
    Claim("ppo_continuous", "bipedalwalker-epochs-10", "K=10 learns slower and less stably than K=80",
          learns_sooner, best="bipedalwalker"),
    Claim("ppo_continuous", "bipedalwalker-update-1500", "updating every 1500 steps never ends up learning",
          trend(final_return, -1, "final return (last 100 episodes)")),
    Claim("ppo_continuous", "bipedalwalker-update-30000", "updating every 30000 steps learns, but much slower",
          learns_sooner, best="bipedalwalker"),
    Claim("ppo_continuous", "bipedalwalker-actor-lr-3e-3", "an actor lr of 3e-3, above the critic's 1e-3, is not beneficial",
          compare(final_return, -1, "final return (last 100 episodes)"), best="bipedalwalker"),
]


def judge(claims: list[Claim], runs: dict[tuple[str, str], list[Run]]) -> list[dict]:
    """One row per claim: verdict and why, or 'not run' where a preset it needs is missing. A
    sequential claim is looked at block by block (look k uses seeds 1 to 5k of each setting) at
    look_tail's level, and its verdict is that of the first look that decides; still inconclusive at
    its last whole block, before its last look, its row's `wants` names the seeds of the next block
    for each of its presets. Any other claim reads the first block."""
    rows = []
    for claim in claims:
        needed = [(claim.script, claim.preset)] + ([(claim.script, claim.best)] if claim.best else [])
        missing = [f"{s}:{p}" for s, p in needed if not runs.get((s, p))]
        wants = {}
        if missing:
            verdict, why = "not run", f"no finished runs of {', '.join(missing)} yet"
        elif getattr(claim.decide, "sequential", False):
            looks = most_seeds(claim.script) // BLOCK
            available = max(1, min(looks, min(len(runs[key]) for key in needed) // BLOCK))
            # look after look: the first that decides is the verdict (a later block, run for another claim
            # on the same settings, does not re-decide it)
            for look in range(1, available + 1):
                seeds = look * BLOCK
                best = runs[(claim.script, claim.best)][:seeds] if claim.best else None
                verdict, why = claim.decide(runs[(claim.script, claim.preset)][:seeds], best, look_tail(claim.script))
                if verdict != "inconclusive":
                    break
            why += f" [look {look} of {looks}]"
            if verdict == "inconclusive" and look < looks:
                wants = {f"{s}:{p}": (seeds + 1, seeds + BLOCK) for s, p in needed}
                why += f"; next: seeds {seeds + 1}-{seeds + BLOCK}"
            elif verdict == "inconclusive":
                why += (f"; at {seeds} seeds, the most this study gives the env, the interval still holds 0: "
                        "any effect is smaller than the seeds' spread can show")
        else:
            best = runs[(claim.script, claim.best)][:BLOCK] if claim.best else None
            verdict, why = claim.decide(runs[(claim.script, claim.preset)][:BLOCK], best)
        rows.append({"script": claim.script, "preset": claim.preset, "best": claim.best, "claim": claim.text,
                     "verdict": verdict, "why": why, "wants": wants})
    return rows


def next_blocks(rows: list[dict]) -> dict[tuple[int, int], list[str]]:
    """{(first seed, last seed): presets} that the rows' undecided claims want next, each preset once,
    at the furthest block any of its claims wants."""
    furthest: dict[str, tuple[int, int]] = {}
    for row in rows:
        for preset, block in row["wants"].items():
            furthest[preset] = max(furthest.get(preset, block), block)
    blocks: dict[tuple[int, int], list[str]] = {}
    for preset, block in furthest.items():
        blocks.setdefault(block, []).append(preset)
    return dict(sorted(blocks.items()))


MORE_SEEDS_SWEEP = "more-seeds"  # the sweep whose records hold every seed past the fifth
BEGIN, END = "<!-- claims.py: begin -->", "<!-- claims.py: end -->"
HEADER = """# Reproducing the report's study

The report's claims beside what `benchmarks/reproduce.py` measured, decided by
`benchmarks/claims.py` by the rules of its docstring. The figures are the PNGs of this folder
(`benchmarks/plot.py`), the numbers per preset in `table.md`. Text outside the generated block
below is kept when claims.py runs again.
"""


@dataclass
class Config:
    sweeps: list[str] = field(default_factory=lambda: ["report"])
    """the sweeps to read (a preset found in two is taken from the first)"""
    runs_root: str = RUNS_DIR
    """the folder that holds the sweeps (runs/ at the top of the repository)"""
    records_root: str = RECORDS_DIR
    """the sweeps' records (reproduce.py --records-root), read for seeds without a run folder under --runs-root"""
    output: str = os.path.join(REPORT_DIR, "REPRODUCTION.md")
    """the Markdown file; only the block between its claims.py markers is rewritten"""


def render(rows: list[dict], times: list[str] | None = None) -> str:
    """The generated block: a table row per claim, the count of each verdict, and the sweeps' time."""
    counts = {v: sum(r["verdict"] == v for r in rows) for v in ("reproduced", "not reproduced", "inconclusive", "not run")}
    lines = [BEGIN, "| # | script | preset | the report's claim | verdict | what we measured |", "|-|-|-|-|-|-|"]
    for i, r in enumerate(rows, 1):
        preset = f"`{r['preset']}`" + (f" vs `{r['best']}`" if r["best"] else "")
        lines.append(f"| {i} | {r['script']} | {preset} | {r['claim']} | **{r['verdict']}** | {r['why']} |")
    lines += ["", "Verdicts: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + ".", *(times or []), END]
    return "\n".join(lines) + "\n"


def study_time(sweeps: dict[str, dict[tuple[str, str], list[Run]]], workers: int = 2) -> list[str]:
    """The time each sweep took, from its runs' own wall seconds (completed.json), with the three
    presets that took longest; the hours `workers` at a time assume the runs kept every worker busy."""
    lines = ["", f"How long the study takes: each run's wall seconds as it reported them, {workers} runs at a time "
             "on the 2-core machine.", "",
             f"| sweep | runs | hours of runs | hours, {workers} at a time | the longest presets (minutes a run) |",
             "|-|-|-|-|-|"]
    total_runs, total_seconds = 0, 0.0
    for sweep, runs in sweeps.items():
        seconds = {f"{s}:{p}": [float(r.summary.get("seconds", 0.0)) for r in seeds] for (s, p), seeds in runs.items()}
        count, spent = sum(len(v) for v in seconds.values()), sum(sum(v) for v in seconds.values())
        longest = sorted(seconds.items(), key=lambda item: -sum(item[1]))[:3]
        named = ", ".join(f"`{name}` {np.mean(v) / 60:.0f}" for name, v in longest)
        lines.append(f"| `{sweep}` | {count} | {spent / 3600:.1f} | {spent / 3600 / workers:.1f} | {named} |")
        total_runs, total_seconds = total_runs + count, total_seconds + spent
    lines.append(f"| all | {total_runs} | {total_seconds / 3600:.1f} | {total_seconds / 3600 / workers:.1f} | |")
    return lines


def write_block(path: str, block: str) -> None:
    """Put `block` between the file's markers, or write a new file of the header and the block."""
    text = open(path).read() if os.path.exists(path) else ""
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + block.rstrip("\n") + text[text.index(END) + len(END):]
    else:
        text = HEADER + "\n" + block
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)


def main(config: Config) -> list[dict]:
    runs = load_sweeps(config.runs_root, config.sweeps, config.records_root)
    if not runs:  # nothing to judge: the verdicts in place stay
        fail("claims.py", f"no finished runs of {', '.join(config.sweeps)} under {config.runs_root} "
                          f"or in {config.records_root}")
    make_folder("claims.py", os.path.dirname(os.path.abspath(config.output)), "--output's folder")
    rows = judge(CLAIMS, runs)
    times = study_time({sweep: load_sweep(config.runs_root, sweep, config.records_root) for sweep in config.sweeps})
    write_block(config.output, render(rows, times))
    for r in rows:
        print(f"{r['verdict']:>15}  {r['script']}:{r['preset']}  {r['claim']}")
    print(config.output)
    for (first, last), presets in next_blocks(rows).items():
        print(f"the next seeds: reproduce.py --sweep {MORE_SEEDS_SWEEP} --records-root results/records --workers 2 "
              f"--first-seed {first} --seeds {last - first + 1} --presets {' '.join(presets)}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Config))
