"""benchmarks/claims.py: the per-seed metrics and the verdict tests on hand-built runs."""

import itertools

import numpy as np
import pytest

import claims
import common
from plot import Run


def run(returns) -> Run:
    returns = np.asarray(returns, dtype=np.float64)
    return Run(returns=returns, steps=np.arange(1, len(returns) + 1) * 10, seconds=np.arange(len(returns), dtype=float))


def test_metrics_on_hand_built_returns():
    r = run(np.arange(1.0, 201.0))  # episode k returns k
    assert claims.final_return(r) == np.mean(np.arange(101.0, 201.0))
    assert claims.episodes_mean(1, 3)(r) == 2.0
    assert claims.episodes_std(1, 3)(r) == pytest.approx(np.std([1.0, 2.0, 3.0]))
    assert claims.late_slope(50)(r) == pytest.approx(100.0)  # +1 per episode
    # episodes of 10, 30 and 60 steps returning 1, 2 and 3: (10 + 60 + 180) / 100
    r = Run(returns=np.array([1.0, 2.0, 3.0]), steps=np.array([10, 40, 100]), seconds=np.zeros(3))
    assert claims.mean_return_over_steps(r) == 2.5
    # reaches 500 at its 2nd episode, then 400 and 500: shortfalls 100 and 0
    assert claims.shortfall_after_solving(run([20, 500, 400, 500])) == 50.0
    assert claims.shortfall_after_solving(run([20, 30])) == 500.0  # never balanced a whole episode
    # the mean curve over seeds of the 100-episode averages peaks where both seeds are high
    assert claims.mean_curve_peak([run([0.0, 10.0]), run([20.0, 30.0, 99.0])], window=1) == 20.0
    # with a window of 2 the first point (an average of one episode) does not count
    assert claims.mean_curve_peak([run([90.0, 0.0, 10.0]), run([90.0, 20.0, 30.0])], window=2) == 50.0  # (45 + 55) / 2


@pytest.mark.parametrize("values, best, direction, verdict", [
    ([1.0, 2.0, 3.0, 4.0], [11.0, 12.0, 13.0, 14.0], -1, "reproduced"),  # every resampled difference in [-13, -7]
    ([1.0, 2.0, 3.0, 4.0], [11.0, 12.0, 13.0, 14.0], +1, "not reproduced"),
    ([1.0, 5.0, 9.0, 13.0], [2.0, 6.0, 10.0, 14.0], -1, "inconclusive"),  # resampled differences from -13 to +11
    ([1.0, 2.0, 3.0], [11.0, 12.0, 13.0, 14.0, 15.0], -1, "reproduced"),  # 3 against 5: p = 1/56 can be reached
])
def test_against_best_needs_the_whole_interval_of_the_difference_on_one_side(values, best, direction, verdict):
    found, why = claims.against_best(values, best, direction, "metric")
    assert found == verdict
    assert why.startswith("metric: IQM ") and "95% interval" in why and "probability of improvement" in why
    assert "too few seeds" not in why


def exact_permutation_p(values: list[float], best: list[float]) -> float:
    """One-sided p of 'values lie below best' by the exact permutation test of the difference of means,
    every split of the pooled values enumerated."""
    pooled, n = values + best, len(values)
    observed = np.mean(values) - np.mean(best)
    splits = [np.mean([pooled[i] for i in chosen]) - np.mean([pooled[i] for i in range(len(pooled)) if i not in chosen])
              for chosen in itertools.combinations(range(len(pooled)), n)]
    return float(np.mean(np.array(splits) <= observed + 1e-12))


def exact_sign_flip_p(values: list[float]) -> float:
    """One-sided p of 'values lie below 0' by the exact sign-flip test of their mean."""
    flips = [np.mean(np.array(signs) * np.abs(values)) for signs in itertools.product([-1, 1], repeat=len(values))]
    return float(np.mean(np.array(flips) <= np.mean(values) + 1e-12))


@pytest.mark.parametrize("n, m", [(2, 2), (3, 3), (4, 4), (3, 5), (2, 6)])
def test_the_smallest_p_is_the_exact_permutation_tests_when_every_seed_agrees(n, m):
    values, best = [float(k) for k in range(n)], [100.0 + k for k in range(m)]  # every seed of one below the other's
    assert claims.smallest_p(n, m) == pytest.approx(exact_permutation_p(values, best))


@pytest.mark.parametrize("n", [1, 2, 4, 5, 6])
def test_the_smallest_p_against_zero_is_the_exact_sign_flip_tests(n):
    assert claims.smallest_p(n) == pytest.approx(exact_sign_flip_p([-1.0 - k for k in range(n)]))


def test_the_seed_counts_a_difference_needs():
    assert [claims.smallest_p(3, 3), claims.smallest_p(4, 4)] == pytest.approx([0.05, 1 / 70])
    assert [n for n in range(1, 8) if claims.too_few_seeds(n, n) is None] == [4, 5, 6, 7]
    assert claims.too_few_seeds(3, 5) is None and claims.too_few_seeds(3, 4) is not None
    assert [n for n in range(1, 9) if claims.too_few_seeds(n) is None] == [6, 7, 8]


def test_two_seeds_against_two_are_inconclusive_whatever_their_interval():
    # the interval alone would decide: every resampled difference lies in [-12, -8]
    assert common.difference_interval([1.0, 2.0], [11.0, 12.0])[1] < 0
    verdict, why = claims.against_best([1.0, 2.0], [11.0, 12.0], -1, "metric")
    assert verdict == "inconclusive"
    assert why.endswith("; too few seeds: 2 against 2 seeds reach at best p = 0.1667 in an exact test, above 0.025 "
                        "(the interval alone: reproduced)")
    assert claims.against_best([1.0], [2.0], -1, "metric")[0] == "inconclusive"  # one seed: nothing to resample
    # five seeds against 0, all below it: the interval excludes 0, an exact test reaches only p = 1/32
    verdict, why = claims.against_zero([-3.0, -2.0, -4.0, -5.0, -1.0], -1, "slope")
    assert verdict == "inconclusive" and "(the interval alone: reproduced)" in why
    assert claims.wider_spread([0.0, 30.0], [0.0, 10.0], "x")[0] == "inconclusive"


def test_against_zero_range_and_spread():
    assert claims.against_zero([-3.0, -2.0, -4.0, -5.0, -1.0, -2.5], -1, "slope")[0] == "reproduced"
    assert claims.against_zero([-3.0, -2.0, -4.0, -5.0, -1.0, -2.5], +1, "slope")[0] == "not reproduced"
    assert claims.against_zero([-1.0, 1.0, 0.5, -2.0, 2.0, 0.1], -1, "slope")[0] == "inconclusive"
    assert claims.in_range(180.0, 170, 250, "peak")[0] == "reproduced"
    assert claims.in_range(-20.0, 170, 250, "peak") == ("not reproduced", "peak: -20.0 (the claim holds within [170, 250])")
    assert claims.wider_spread([0.0, 30.0, 0.0, 30.0], [0.0, 10.0, 0.0, 10.0], "x")[0] == "reproduced"
    assert claims.wider_spread([0.0, 10.0, 0.0, 10.0], [0.0, 12.0, 0.0, 12.0], "x")[0] == "inconclusive"
    assert claims.wider_spread([0.0, 5.0, 0.0, 5.0], [0.0, 10.0, 0.0, 10.0], "x")[0] == "not reproduced"


def test_never_reaches_is_inconclusive_when_the_best_does_not_reach_either():
    low, high = [run(np.full(150, 100.0))], [run(np.full(150, 250.0))]
    assert claims.never_reaches(200)(low, high)[0] == "reproduced"
    assert claims.never_reaches(200)(high, high)[0] == "not reproduced"
    assert claims.never_reaches(200)(low, low)[0] == "inconclusive"


def test_a_tight_spread_far_from_500_is_no_convergence():
    flat_low = [run(np.full(500, 40.0) + i) for i in range(4)]          # no spread, never learned
    noisy_top = [run(np.where(np.arange(500) % 2, 500.0, 300.0 + i)) for i in range(4)]
    tight_top = [run(np.full(500, 495.0 + i)) for i in range(4)]
    assert claims.converges_tightly(flat_low, noisy_top, 381, 500)[0] == "not reproduced"
    assert claims.converges_tightly(tight_top, noisy_top, 381, 500)[0] == "reproduced"


def test_judge_marks_claims_without_runs_and_renders_every_claim():
    runs = {("ddqn", "cartpole"): [run(np.full(500, 500.0 - 10 * k)) for k in range(5)],
            ("ddqn", "cartpole-buffer-500"): [run(np.r_[np.full(400, 500.0), np.full(100, 100.0 + 10 * k)])
                                              for k in range(5)]}
    rows = claims.judge(claims.CLAIMS, runs)
    assert len(rows) == len(claims.CLAIMS)
    by_preset = {(r["preset"], r["claim"]): r["verdict"] for r in rows}
    assert by_preset[("cartpole-buffer-500", "capacity 500: worse performance towards the end of the 500 episodes")] \
        == "reproduced"
    assert by_preset[("cartpole-buffer-3000", "capacity 3000: the dips are even larger than with 1000")] == "not run"
    assert {r["verdict"] for r in rows if r["script"] != "ddqn"} == {"not run"}
    block = claims.render(rows)
    assert block.count("\n| ") == len(rows) + 1  # the header and a row per claim
    assert "Verdicts: 1 reproduced, " in block


def test_each_look_splits_the_error_evenly_over_the_looks_a_claim_may_take():
    # CartPole and LunarLander: 4 looks (5, 10, 15, 20 seeds), each at 1 - 0.05 / 4; BipedalWalker: 2 looks
    assert claims.look_tail("ddqn") == claims.look_tail("ppo") == pytest.approx(0.00625)
    assert claims.look_tail("ppo_continuous") == pytest.approx(0.0125)
    values, best = [1.0, 4.0, 2.0, 6.0, 3.0], [5.0, 9.0, 7.0, 8.0, 12.0]
    verdict, why = claims.against_best(values, best, -1, "metric", tail=0.00625)
    low, high = common.difference_interval(values, best, confidence=0.9875)
    assert f"98.75% interval [{low:+.1f}, {high:+.1f}]" in why
    assert verdict == ("reproduced" if high < 0 else "inconclusive")
    # the wider interval of a look holds 0 where the 95% one does not
    values, best = [1.0, 2.0, 3.0, 4.0, 5.0], [3.5, 4.5, 5.5, 6.5, 7.5]
    assert common.difference_interval(values, best)[1] < 0 < common.difference_interval(values, best, 0.9875)[1]
    assert claims.against_best(values, best, -1, "metric")[0] == "reproduced"
    assert claims.against_best(values, best, -1, "metric", tail=0.00625)[0] == "inconclusive"
    # 5 seeds against 0 never suffice at a look's tail (1/32); 8 do (1/256 < 0.00625)
    assert claims.too_few_seeds(7, tail=0.00625) and claims.too_few_seeds(8, tail=0.00625) is None


BUFFER_500 = "capacity 500: worse performance towards the end of the 500 episodes"


def cartpole_runs(best_level: list[float], variation_level: list[float]) -> dict:
    """Seeds of ddqn cartpole and cartpole-buffer-500 whose episodes 401-500 return the levels given."""
    return {("ddqn", "cartpole"): [run(np.full(500, level)) for level in best_level],
            ("ddqn", "cartpole-buffer-500"): [run(np.full(500, level)) for level in variation_level]}


def test_a_sequential_claim_reads_whole_blocks_and_asks_for_the_next():
    (claim,) = [c for c in claims.CLAIMS if c.text == BUFFER_500]
    # seeds 1-5 overlap; seeds 6-7 would decide it but do not make a block: look 1 reads seeds 1-5 alone
    runs = cartpole_runs([300, 320, 340, 360, 380, 500, 500], [310, 330, 350, 370, 390, 0, 0])
    (row,) = claims.judge([claim], runs)
    assert row["verdict"] == "inconclusive" and "[look 1 of 4]" in row["why"] and "seeds 5 and 5" in row["why"]
    assert row["wants"] == {"ddqn:cartpole-buffer-500": (6, 10), "ddqn:cartpole": (6, 10)}
    assert row["why"].endswith("; next: seeds 6-10")
    # seeds 6-10 make look 2, on 10 seeds each: lower for sure
    runs = cartpole_runs([300, 320, 340, 360, 380] + [500] * 5, [310, 330, 350, 370, 390] + [0] * 5)
    (row,) = claims.judge([claim], runs)
    assert row["verdict"] == "reproduced" and "[look 2 of 4]" in row["why"] and row["wants"] == {}
    # decided at look 1, it stays decided: seeds 6-10, run for another claim on these settings, do not re-decide it
    runs = cartpole_runs([300, 320, 340, 360, 380] + [0] * 5, [10, 20, 30, 40, 50] + [900] * 5)
    (row,) = claims.judge([claim], runs)
    assert row["verdict"] == "reproduced" and "[look 1 of 4]" in row["why"] and "seeds 5 and 5" in row["why"]
    # the last look: no more seeds, and the reason why it stays open
    levels = list(np.tile([300.0, 320.0, 340.0, 360.0, 380.0], 4))
    (row,) = claims.judge([claim], cartpole_runs(levels, [level + 10 for level in levels]))
    assert row["verdict"] == "inconclusive" and "[look 4 of 4]" in row["why"] and row["wants"] == {}
    assert "at 20 seeds, the most this study gives the env, the interval still holds 0" in row["why"]


def test_a_level_is_decided_on_the_first_block_whatever_seeds_follow():
    (claim,) = [c for c in claims.CLAIMS if c.text == "the best setting converges close to 200"]
    runs = {("ppo", "lunarlander"): [run(np.full(100, 200.0))] * 5 + [run(np.full(100, -900.0))] * 5}
    (row,) = claims.judge([claim], runs)
    assert row["verdict"] == "reproduced" and row["why"].startswith("mean over seeds of the final return "
                                                                     "(last 100 episodes): 200.0")


def test_the_next_blocks_name_each_preset_once_at_its_furthest_block():
    rows = [{"wants": {"ddqn:cartpole": (6, 10), "ddqn:cartpole-buffer-500": (6, 10)}},
            {"wants": {"ddqn:cartpole": (11, 15), "ddqn:cartpole-buffer-3000": (11, 15)}}, {"wants": {}}]
    assert claims.next_blocks(rows) == {(6, 10): ["ddqn:cartpole-buffer-500"],
                                        (11, 15): ["ddqn:cartpole", "ddqn:cartpole-buffer-3000"]}


def test_a_second_run_rewrites_only_the_generated_block(tmp_path):
    path = str(tmp_path / "REPRODUCTION.md")
    claims.write_block(path, claims.render([]))
    assert open(path).read().startswith(claims.HEADER)
    with open(path, "a") as f:
        f.write("\nA note of ours.\n")
    rows = [{"script": "ddqn", "preset": "cartpole", "best": None, "claim": "c", "verdict": "reproduced", "why": "w"}]
    claims.write_block(path, claims.render(rows))
    text = open(path).read()
    assert text.startswith(claims.HEADER) and text.endswith("\nA note of ours.\n")
    assert text.count(claims.BEGIN) == 1 and "| 1 | ddqn | `cartpole` | c | **reproduced** | w |" in text


# --- the statistics (benchmarks/common.py) on hand-computed cases ---------------------------------


def test_the_interquartile_mean_drops_a_quarter_at_each_end():
    assert common.iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == 3.0          # floor(5 / 4) = 1 dropped at each end
    assert common.iqm([5.0, 1.0, 8.0, 2.0, 7.0, 3.0, 6.0, 4.0]) == 4.5  # 2 dropped: the mean of 3, 4, 5, 6
    assert common.iqm([1.0, 2.0, 3.0]) == 2.0                      # fewer than 4: the plain mean
    np.testing.assert_array_equal(common.iqm(np.array([[1.0, 2.0, 3.0, 4.0, 100.0], [0.0, 0.0, 9.0, 9.0, 9.0]])),
                                  [3.0, 6.0])


def test_bootstrap_intervals_on_cases_counted_by_hand():
    # two seeds 0 and 10: a resample's IQM (their mean) is 0, 5 or 10 with chances 1/4, 1/2, 1/4,
    # so the 2.5th and 97.5th percentiles are 0 and 10
    assert common.iqm_interval([0.0, 10.0]) == (0.0, 10.0)
    assert common.iqm_interval([7.0, 7.0, 7.0]) == (7.0, 7.0)
    low, high = common.iqm_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 <= low < common.iqm([1.0, 2.0, 3.0, 4.0, 5.0]) < high <= 5.0
    assert common.difference_interval([10.0, 10.0], [0.0, 0.0]) == (10.0, 10.0)



def test_the_interval_is_the_95_percent_percentile_bootstrap_of_the_iqm():
    from scipy import stats  # here, not at the top: its import (about 2 s) is paid by the worker that runs these two

    # replayed independently: the same resamples (the generator's draws), scipy's IQM of each, the
    # 2.5th and 97.5th percentiles; another confidence level, IQM or resampling differs
    values = np.array([3.0, -1.0, 8.0, 2.5, 6.0, 0.5, 4.0])
    draws = np.random.default_rng(7).integers(0, len(values), size=(common.BOOTSTRAP_SAMPLES, len(values)))
    estimates = stats.trim_mean(values[draws], 0.25, axis=1)
    assert common.iqm_interval(values, seed=7) == pytest.approx(tuple(np.percentile(estimates, [2.5, 97.5])), abs=1e-12)
    assert common.iqm_interval(values, seed=7) != common.iqm_interval(values, seed=8)
    reference = np.array([1.0, 2.0, -3.0, 0.0, 5.0])
    rng = np.random.default_rng(7)
    first = values[rng.integers(0, len(values), size=(common.BOOTSTRAP_SAMPLES, len(values)))]
    second = reference[rng.integers(0, len(reference), size=(common.BOOTSTRAP_SAMPLES, len(reference)))]
    differences = stats.trim_mean(first, 0.25, axis=1) - stats.trim_mean(second, 0.25, axis=1)
    assert common.difference_interval(values, reference, seed=7) == pytest.approx(
        tuple(np.percentile(differences, [2.5, 97.5])), abs=1e-12)


def test_the_statistics_agree_with_scipy_on_random_data():
    from scipy import stats

    rng = np.random.default_rng(0)
    for n in range(1, 40):
        values, reference = rng.normal(size=n), rng.integers(0, 4, size=rng.integers(1, 12)).astype(float)  # ties
        assert common.iqm(values) == pytest.approx(stats.trim_mean(values, 0.25), abs=1e-12)
        u = stats.mannwhitneyu(values.round(1), reference, alternative="two-sided").statistic
        assert common.probability_of_improvement(values.round(1), reference) == pytest.approx(
            u / (n * len(reference)), abs=1e-12)


def test_the_interval_covers_the_true_iqm_about_95_times_in_100():
    # 400 samples of 10 seeds from N(0, 1), whose IQM is 0: a 95% interval holds 0 in about 95% of
    # them. The percentile bootstrap of 10 undercovers a little (about 90% here); a 50% or 99.95%
    # interval, or one of another statistic, falls far outside [0.85, 0.99]
    rng = np.random.default_rng(1)
    bounds = [common.iqm_interval(rng.normal(size=10), reps=2000, seed=k) for k in range(400)]
    covered = np.mean([low <= 0.0 <= high for low, high in bounds])
    assert 0.85 <= covered <= 0.99, covered


def test_probability_of_improvement_counts_ties_half():
    assert common.probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert common.probability_of_improvement([1.0, 2.0], [1.0, 2.0]) == 0.5   # (0.5 + 0 + 1 + 0.5) / 4
    assert common.probability_of_improvement([2.0], [1.0, 2.0, 3.0]) == 0.5   # (1 + 0.5 + 0) / 3
    assert common.probability_of_improvement([0.0], [1.0]) == 0.0


def test_the_study_time_sums_each_sweeps_runs_and_names_the_longest_presets():
    def timed(seconds):
        return Run(returns=np.zeros(1), steps=np.ones(1), seconds=np.zeros(1), summary={"seconds": seconds})

    sweeps = {"a": {("ppo", "x"): [timed(600.0), timed(1200.0)], ("ppo", "y"): [timed(60.0)]},
              "b": {("ddqn", "z"): [timed(7200.0)]}}
    assert claims.study_time(sweeps)[3:] == [
        "| sweep | runs | hours of runs | hours, 2 at a time | the longest presets (minutes a run) |", "|-|-|-|-|-|",
        "| `a` | 3 | 0.5 | 0.3 | `ppo:x` 15, `ppo:y` 1 |",
        "| `b` | 1 | 2.0 | 1.0 | `ddqn:z` 120 |",
        "| all | 4 | 2.5 | 1.3 | |"]


def test_sweeps_add_their_seeds_and_the_first_named_keeps_a_seed_both_hold(tmp_path):
    records = str(tmp_path / "records")
    for sweep, seed, level in (("report", 1, 1.0), ("report", 2, 2.0), ("more-seeds", 2, -2.0), ("more-seeds", 3, 3.0),
                               ("more-seeds", 10, 10.0)):
        common.write_record(common.Run(np.full(2, level), np.array([5, 10]), np.zeros(2), {}),
                            common.record_path(records, sweep, "ddqn", "cartpole", seed))
    runs = common.load_sweeps(str(tmp_path / "runs"), ["report", "more-seeds"], records)
    assert [run.returns[0] for run in runs[("ddqn", "cartpole")]] == [1.0, 2.0, 3.0, 10.0]  # in seed order
    runs = common.load_sweeps(str(tmp_path / "runs"), ["more-seeds", "report"], records)
    assert [run.returns[0] for run in runs[("ddqn", "cartpole")]] == [1.0, -2.0, 3.0, 10.0]
