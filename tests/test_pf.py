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
