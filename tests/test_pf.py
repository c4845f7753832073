"""The particle-filter core: log-sum-exp, ESS, systematic resampling."""

import numpy as np

from vizloc import pf


def test_logsumexp_matches_direct_sum_and_survives_large_values():
    a = np.array([1.0, 2.0, 3.0])
    assert abs(pf.logsumexp(a) - np.log(np.exp(a).sum())) < 1e-12
    big = np.array([1000.0, 1000.0])
    assert abs(pf.logsumexp(big) - (1000.0 + np.log(2.0))) < 1e-9


def test_all_minus_inf_likelihoods_give_uniform_weights_not_nan():
    lw = pf.log_normalize(np.full(5, -np.inf))
    assert np.all(np.isfinite(lw))
    np.testing.assert_allclose(np.exp(lw), 0.2)
    lw_nan = pf.log_normalize(np.array([np.nan, -np.inf, np.nan]))
    np.testing.assert_allclose(np.exp(lw_nan), 1 / 3)
    assert pf.effective_sample_size(np.full(4, -np.inf)) == 4.0


def test_log_normalize_sums_to_one_and_keeps_ratios():
    lw = pf.log_normalize(np.log(np.array([1.0, 3.0, 6.0])))
    np.testing.assert_allclose(np.exp(lw), [0.1, 0.3, 0.6])


def test_ess_is_n_for_equal_weights_and_one_for_a_single_particle():
    assert abs(pf.effective_sample_size(np.zeros(100)) - 100.0) < 1e-9
    lw = np.full(100, -np.inf)
    lw[7] = 0.0
    assert abs(pf.effective_sample_size(lw) - 1.0) < 1e-12
    w = np.array([0.5, 0.25, 0.25])
    assert abs(pf.effective_sample_size(np.log(w)) - 1 / np.sum(w**2)) < 1e-12


def test_systematic_resampling_copies_each_particle_floor_or_ceil_of_n_w():
    rng = np.random.default_rng(3)
    n = 1000
    w = rng.dirichlet(np.ones(n) * 0.3)
    for _ in range(20):
        idx = pf.systematic_resample(np.log(w), rng)
        assert idx.shape == (n,) and idx.dtype == np.int64
        counts = np.bincount(idx, minlength=n)
        expected = n * w
        assert np.all(counts >= np.floor(expected) - 1e-9)
        assert np.all(counts <= np.ceil(expected) + 1e-9)


def test_resampling_a_degenerate_set_keeps_only_the_surviving_particle():
    lw = np.full(50, -np.inf)
    lw[11] = -3.0
    idx = pf.systematic_resample(lw, np.random.default_rng(0))
    assert np.all(idx == 11)


def test_weighted_mean_std_and_quantiles():
    v = np.array([0.0, 10.0])
    lw = np.log(np.array([0.75, 0.25]))
    mean, std = pf.weighted_mean_std(v, lw)
    assert abs(mean - 2.5) < 1e-12
    assert abs(std - np.sqrt(0.75 * 2.5**2 + 0.25 * 7.5**2)) < 1e-12
    q = pf.weighted_quantiles(v, lw, np.array([0.5, 0.9]))
    np.testing.assert_array_equal(q, [0.0, 10.0])


# Edge cases that pin each rule (found by mutation testing: scripts/mutation.py)
def test_logsumexp_of_one_value_empty_and_infinite_inputs():
    assert pf.logsumexp(np.array([3.0])) == 3.0
    assert pf.logsumexp(np.array([])) == float("-inf")
    assert pf.logsumexp(np.array([-np.inf, -np.inf])) == float("-inf")
    assert pf.logsumexp(np.array([0.0, np.inf])) == float("inf")
    assert pf.logsumexp(np.array([np.nan, 0.0])) == float("-inf")  # no number to trust


def test_logsumexp_computes_in_float64_whatever_the_input():
    # exp(-20) is below float32's resolution next to 1, not float64's
    got = pf.logsumexp(np.array([0.0, -20.0], dtype=np.float32))
    assert abs(got - np.log1p(np.exp(-20.0))) < 1e-15 and got > 0.0


def test_log_normalize_edge_cases():
    np.testing.assert_array_equal(pf.log_normalize(np.array([5.0])), [0.0])
    assert pf.log_normalize(np.array([])).shape == (0,)
    # NaN is a zero weight beside a finite one
    np.testing.assert_array_equal(pf.log_normalize(np.array([np.nan, 0.0])), [-np.inf, 0.0])
    # +inf weights share all the mass
    np.testing.assert_array_equal(
        pf.log_normalize(np.array([np.inf, 0.0, np.inf])), [-np.log(2), -np.inf, -np.log(2)]
    )
    out = pf.log_normalize(np.array([0.0, -20.0], dtype=np.float32))
    assert out.dtype == np.float64
    assert abs(out[0] + np.log1p(np.exp(-20.0))) < 1e-15


def test_ess_of_one_particle_and_of_none():
    assert pf.effective_sample_size(np.array([-7.0])) == 1.0
    assert pf.effective_sample_size(np.array([])) == 0.0


class _ZeroDraw:
    """An RNG whose uniform draw is exactly 0: the edge of systematic resampling."""

    def random(self) -> float:
        return 0.0


def test_systematic_resampling_never_picks_a_zero_weight_particle_at_a_bin_edge():
    lw = np.array([-np.inf, np.log(0.5), np.log(0.5)])
    idx = pf.systematic_resample(lw, _ZeroDraw())  # type: ignore[arg-type]
    np.testing.assert_array_equal(idx, [1, 1, 2])  # positions 0, 1/3, 2/3


def test_weighted_std_is_exact_for_small_spreads_and_float32_values():
    mean, std = pf.weighted_mean_std(np.array([0.0, 0.1]), np.zeros(2))
    assert abs(mean - 0.05) < 1e-15 and abs(std - 0.05) < 1e-15
    v32 = np.array([0.1, 0.2, 0.7], dtype=np.float32)
    lw = np.log(np.array([0.2, 0.3, 0.5]))
    v = v32.astype(np.float64)
    w = np.array([0.2, 0.3, 0.5])
    m = float(np.sum(w * v))
    _, std32 = pf.weighted_mean_std(v32, lw)
    assert abs(std32 - np.sqrt(np.sum(w * (v - m) ** 2))) < 1e-15


def test_weighted_quantiles_at_the_cdf_steps_and_beyond_the_ends():
    v = np.array([0.0, 1.0, 2.0])
    lw = np.zeros(3)
    # the inverse CDF: the first value whose cumulative weight reaches q
    q = pf.weighted_quantiles(v, lw, np.array([0.0, 0.3, 0.5, 0.9, 1.0]))
    np.testing.assert_array_equal(q, [0.0, 0.0, 1.0, 2.0, 2.0])
    two = pf.weighted_quantiles(np.array([0.0, 10.0]), np.zeros(2), np.array([0.5]))
    np.testing.assert_array_equal(two, [0.0])  # q on a step takes the lower value
    # probabilities beyond [0, 1] give the extreme values
    np.testing.assert_array_equal(pf.weighted_quantiles(v, lw, np.array([-0.5, 1.5])), [0.0, 2.0])
    out = pf.weighted_quantiles(v.astype(np.float32), lw, np.array([0.5]))
    assert out.dtype == np.float64
