"""benchmarks/claims.py: the per-seed metrics and the verdict tests on hand-built runs."""

import numpy as np
import pytest
from scipy import stats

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
    # reaches 500 at its 2nd episode, then 400 and 500: shortfalls 100 and 0
    assert claims.shortfall_after_solving(run([20, 500, 400, 500])) == 50.0
    assert claims.shortfall_after_solving(run([20, 30])) == 500.0  # never balanced a whole episode
    # the mean curve over seeds of the 100-episode averages peaks where both seeds are high
    assert claims.mean_curve_peak([run([0.0, 10.0]), run([20.0, 30.0, 99.0])], window=1) == 20.0
    # with a window of 2 the first point (an average of one episode) does not count
    assert claims.mean_curve_peak([run([90.0, 0.0, 10.0]), run([90.0, 20.0, 30.0])], window=2) == 50.0  # (45 + 55) / 2


@pytest.mark.parametrize("values, best, direction, verdict", [
    ([1.0, 2.0, 3.0], [11.0, 12.0, 13.0], -1, "reproduced"),      # every resampled difference lies in [-12, -8]
    ([1.0, 2.0, 3.0], [11.0, 12.0, 13.0], +1, "not reproduced"),
    ([1.0, 5.0, 9.0], [2.0, 6.0, 10.0], -1, "inconclusive"),       # resampled differences from -9 to +7
    ([1.0], [2.0], -1, "inconclusive"),                            # one seed: no spread to resample
])
def test_against_best_needs_the_whole_interval_of_the_difference_on_one_side(values, best, direction, verdict):
    found, why = claims.against_best(values, best, direction, "metric")
    assert found == verdict
    assert why.startswith("metric: IQM ") and "95% interval" in why and "probability of improvement" in why


def test_against_zero_range_and_spread():
    assert claims.against_zero([-3.0, -2.0, -4.0], -1, "slope")[0] == "reproduced"
    assert claims.against_zero([-1.0, 1.0, 0.5], -1, "slope")[0] == "inconclusive"
    assert claims.in_range(180.0, 170, 250, "peak")[0] == "reproduced"
    assert claims.in_range(-20.0, 170, 250, "peak") == ("not reproduced", "peak: -20.0 (the claim holds within [170, 250])")
    assert claims.wider_spread([0.0, 30.0], [0.0, 10.0], "x")[0] == "reproduced"
    assert claims.wider_spread([0.0, 10.0], [0.0, 12.0], "x")[0] == "inconclusive"
    assert claims.wider_spread([0.0, 5.0], [0.0, 10.0], "x")[0] == "not reproduced"


def test_never_reaches_is_inconclusive_when_the_best_does_not_reach_either():
    low, high = [run(np.full(150, 100.0))], [run(np.full(150, 250.0))]
    assert claims.never_reaches(200)(low, high)[0] == "reproduced"
    assert claims.never_reaches(200)(high, high)[0] == "not reproduced"
    assert claims.never_reaches(200)(low, low)[0] == "inconclusive"


def test_a_tight_spread_far_from_500_is_no_convergence():
    flat_low = [run(np.full(500, 40.0) + i) for i in range(3)]          # no spread, never learned
    noisy_top = [run(np.where(np.arange(500) % 2, 500.0, 300.0 + i)) for i in range(3)]
    tight_top = [run(np.full(500, 495.0 + i)) for i in range(3)]
    assert claims.converges_tightly(flat_low, noisy_top, 381, 500)[0] == "not reproduced"
    assert claims.converges_tightly(tight_top, noisy_top, 381, 500)[0] == "reproduced"


def test_judge_marks_claims_without_runs_and_renders_every_claim():
    runs = {("ddqn", "cartpole"): [run(np.full(500, 500.0)), run(np.full(500, 480.0))],
            ("ddqn", "cartpole-buffer-500"): [run(np.r_[np.full(400, 500.0), np.full(100, 100.0)]),
                                              run(np.r_[np.full(400, 500.0), np.full(100, 120.0)])]}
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
    # replayed independently: the same resamples (the generator's draws), scipy's IQM of each, the
    # 2.5th and 97.5th percentiles; another confidence level, IQM or resampling differs
    values = np.array([3.0, -1.0, 8.0, 2.5, 6.0, 0.5, 4.0])
    draws = np.random.default_rng(7).integers(0, len(values), size=(common.BOOTSTRAP_SAMPLES, len(values)))
    estimates = stats.trim_mean(values[draws], 0.25, axis=1)
    assert common.iqm_interval(values, seed=7) == pytest.approx(tuple(np.percentile(estimates, [2.5, 97.5])), abs=1e-12)
    assert common.iqm_interval(values, seed=7) == common.iqm_interval(values, seed=7)  # seeded
    assert common.iqm_interval(values, seed=7) != common.iqm_interval(values, seed=8)
    reference = np.array([1.0, 2.0, -3.0, 0.0, 5.0])
    rng = np.random.default_rng(7)
    first = values[rng.integers(0, len(values), size=(common.BOOTSTRAP_SAMPLES, len(values)))]
    second = reference[rng.integers(0, len(reference), size=(common.BOOTSTRAP_SAMPLES, len(reference)))]
    differences = stats.trim_mean(first, 0.25, axis=1) - stats.trim_mean(second, 0.25, axis=1)
    assert common.difference_interval(values, reference, seed=7) == pytest.approx(
        tuple(np.percentile(differences, [2.5, 97.5])), abs=1e-12)


def test_the_statistics_agree_with_scipy_on_random_data():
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
