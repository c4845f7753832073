"""The route filter's observation model, function by function, on numbers worked out by hand:
the per-key-frame calibration of K(t), the standard scores against the background, z at the
particles and the log likelihood (vizloc.route.observation; the equations in
vizloc.route.filter)."""

from dataclasses import replace

import numpy as np
import pytest

from vizloc.route import filter as rf
from vizloc.route.observation import (
    clean_z,
    competitors,
    keyframe_normalise,
    log_likelihood,
    map_informativeness,
    observation_weight,
    standard_scores,
    z_at,
)

MODEL = rf.RouteModel(
    keyframe_s_m=np.array([0.0, 1.0, 2.0, 3.0]), nominal_speed_mps=1.0, keyframe_spacing_m=1.0
)
CFG = rf.RouteFilterConfig(
    n_particles=10, likelihood_lambda=0.3, likelihood_floor=1e-3, keyframe_mean_alpha=0.1
)


def _state(mean: list[float] | None, count: list[int] | None) -> rf.FilterState:
    st = rf.init_state(MODEL, CFG, np.random.default_rng(0))
    return replace(
        st,
        kf_mean=None if mean is None else np.array(mean, dtype=np.float64),
        kf_count=None if count is None else np.array(count, dtype=np.int64),
    )


# --------------------------------------------------------------------------- calibration
def test_without_running_means_the_scores_pass_through_as_float64() -> None:
    out, mean, count = keyframe_normalise(
        np.array([1.0, 2.0], dtype=np.float32), np.array([0, 1]), _state(None, None), CFG
    )
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [1.0, 2.0])
    assert mean.shape == (0,) and count.shape == (0,) and count.dtype == np.int64


def test_the_running_mean_is_subtracted_once_enough_frames_were_seen() -> None:
    n = CFG.keyframe_mean_min_count  # 5
    st = _state([10.0, 10.0, 10.0, 10.0], [n - 1, n, 0, 100])
    scores = np.array([12.0, 12.0, 12.0, 12.0])
    out, mean, count = keyframe_normalise(scores, np.array([0, 1, 2, 3]), st, CFG)
    np.testing.assert_array_equal(out, [12.0, 2.0, 12.0, 2.0])  # only count >= min_count
    # w = max(alpha, 1 / (count + 1)): a plain mean at first, then exponential with alpha
    np.testing.assert_allclose(
        mean, [10.0 + 2.0 / n, 10.0 + 2.0 / (n + 1), 12.0, 10.0 + 0.1 * 2.0], rtol=1e-15
    )
    np.testing.assert_array_equal(count, [n, n + 1, 1, 101])


def test_only_scored_finite_key_frames_update_and_the_state_is_not_touched() -> None:
    st = _state([1.0, 2.0, 3.0, 4.0], [7, 7, 7, 7])
    out, mean, count = keyframe_normalise(np.array([np.inf, 5.0]), np.array([1, 3]), st, CFG)
    assert out[0] == np.inf and out[1] == 5.0 - 4.0
    np.testing.assert_array_equal(mean[[0, 1, 2]], [1.0, 2.0, 3.0])  # unscored or not finite
    assert mean[3] == pytest.approx(4.0 + 0.125 * 1.0)  # w = 1 / 8 > alpha
    np.testing.assert_array_equal(count, [7, 7, 7, 8])
    np.testing.assert_array_equal(st.kf_mean, [1.0, 2.0, 3.0, 4.0])  # copies were changed
    np.testing.assert_array_equal(st.kf_count, [7, 7, 7, 7])


def test_once_localized_only_the_random_sample_updates_the_means() -> None:
    # key frames 0-2 scored because the particles are there, 3 as the map's random sample:
    # all four are calibrated, but only 3 learns (0-2 would learn their own match's score)
    st = _state([1.0, 1.0, 1.0, 1.0], [9, 9, 9, 9])
    scores = np.array([6.0, 8.0, 6.0, 2.0])
    out, mean, count = keyframe_normalise(
        scores, np.array([0, 1, 2, 3]), st, CFG, background=np.array([3])
    )
    np.testing.assert_array_equal(out, [5.0, 7.0, 5.0, 1.0])
    np.testing.assert_array_equal(mean[:3], [1.0, 1.0, 1.0])
    assert mean[3] == pytest.approx(1.0 + 0.1 * 1.0)
    np.testing.assert_array_equal(count, [9, 9, 9, 10])


# --------------------------------------------------------------------------- standard scores
def test_standard_scores_are_median_and_mad_of_the_finite_background() -> None:
    bg = np.array([1.0, 2.0, 3.0, 4.0, 100.0, np.nan, -np.inf])  # MAD of |bg - 3|: 1
    z = standard_scores(np.array([3.0, 3.0 + 1.4826, 3.0 - 2 * 1.4826]), bg)
    np.testing.assert_allclose(z, [0.0, 1.0, -2.0], atol=1e-12)
    out = standard_scores(np.array([4.0], dtype=np.float32), bg.astype(np.float32))
    assert out.dtype == np.float64


def test_a_background_of_one_value_or_without_spread() -> None:
    # one value: MAD 0, std 0: the scale is 1
    np.testing.assert_array_equal(standard_scores(np.array([7.0]), np.array([5.0])), [2.0])
    # most values equal: MAD 0, so the standard deviation is the scale
    bg = np.array([5.0, 5.0, 5.0, 5.0, 6.0])
    np.testing.assert_allclose(standard_scores(np.array([5.8]), bg), [0.8 / np.std(bg)])
    # all equal: no scale at all, 1
    np.testing.assert_array_equal(standard_scores(np.array([6.5]), np.full(4, 5.0)), [1.5])


def test_a_background_with_no_finite_value_gives_nan_scores() -> None:
    z = standard_scores(np.array([1.0, 2.0]), np.array([np.nan, np.inf]))
    assert z.shape == (2,) and np.all(np.isnan(z))


# --------------------------------------------------------------------------- z and likelihood
def test_z_is_interpolated_inside_the_map_and_zero_outside() -> None:
    zc = np.array([0.0, 2.0, 4.0, -2.0])
    s = np.array([-0.5, 0.0, 0.5, 2.5, 3.0, 3.1])
    np.testing.assert_allclose(z_at(s, zc, MODEL), [0.0, 0.0, 1.0, 1.0, -2.0, 0.0])
    assert z_at(np.array([0.0]), np.array([5.0, 0, 0, 0]), MODEL)[0] == 5.0  # the end is inside


def test_clean_z_sets_non_finite_entries_to_the_worst_finite_one() -> None:
    np.testing.assert_array_equal(
        clean_z(np.array([1.0, -np.inf, np.nan, -3.0])), [1.0, -3.0, -3.0, -3.0]
    )
    assert clean_z(np.array([np.nan, -np.inf])) is None


def test_log_likelihood_is_exp_of_lambda_z_below_the_best_plus_the_floor() -> None:
    z = np.array([0.0, 1.0, 3.0, -1.0])
    s = np.array([0.0, 1.0, 2.0, 2.5, -10.0])
    ll = log_likelihood(s, z, MODEL, CFG)
    z_s = np.array([0.0, 1.0, 3.0, 1.0, 0.0])  # interpolated; 0 outside the map
    np.testing.assert_allclose(ll, np.log(np.exp(0.3 * (z_s - 3.0)) + 1e-3), rtol=1e-12)
    assert ll[2] == pytest.approx(np.log(1.0 + 1e-3))  # the best place: like 1


def test_a_frame_below_the_background_everywhere_is_measured_against_zero() -> None:
    z = np.array([-0.5, 0.4, -1.0, -2.0])
    ll = log_likelihood(np.array([1.0, 3.0]), z, MODEL, CFG)
    # z_max = max(max z, 0) = 0.4 here, not 1 (or a floor of 1)
    np.testing.assert_allclose(ll, np.log(np.exp(0.3 * (np.array([0.4, -2.0]) - 0.4)) + 1e-3))
    all_low = log_likelihood(np.array([1.0]), np.full(4, -1.0), MODEL, CFG)
    np.testing.assert_allclose(all_low, [np.log(np.exp(0.3 * -1.0) + 1e-3)])


def test_a_frame_with_no_finite_z_says_nothing() -> None:
    s = np.array([[0.0, 1.0], [2.0, 3.0]])
    ll = log_likelihood(s, np.full(4, np.nan), MODEL, CFG)
    assert ll.shape == (2, 2) and np.all(ll == 0.0)


def test_edges_of_the_calibration_and_of_the_scale() -> None:
    # means without counts (or counts without means) is no calibration: scores pass through
    st = replace(_state([1.0, 1.0, 1.0, 1.0], [9, 9, 9, 9]), kf_count=None)
    out, mean, _ = keyframe_normalise(np.array([3.0]), np.array([0]), st, CFG)
    np.testing.assert_array_equal(out, [3.0])
    assert mean.shape == (0,)
    # float32 scores below the count: still float64 out
    st = _state([1.0, 1.0, 1.0, 1.0], [0, 0, 0, 0])
    out, _, _ = keyframe_normalise(np.array([3.0], np.float32), np.array([0]), st, CFG)
    assert out.dtype == np.float64
    # a small MAD (0.1, under 1) is the scale; it is not replaced by the standard deviation
    bg = np.array([0.1, 0.2, 0.3, 0.4, 10.0])
    np.testing.assert_allclose(standard_scores(np.array([0.3 + 0.14826]), bg), [1.0])
    # a float32 background is computed in float64
    bg32 = np.array([0.1, 0.7, 1.3, 2.9], dtype=np.float32)
    s = np.array([0.45, 2.0])
    np.testing.assert_allclose(
        standard_scores(s, bg32), standard_scores(s, bg32.astype(np.float64)), rtol=1e-15
    )


# --------------------------------------------------------------------------- frame weight
def test_competitors_count_the_key_frames_within_the_margin_of_the_best() -> None:
    z = np.zeros(100)
    z[10] = 6.0
    z[[20, 30]] = 4.5  # within 2 of the best; 3.9 is not
    z[40] = 3.9
    assert competitors(z, None, 2.0) == 3.0
    # a flat frame: every key frame as good as the best
    assert competitors(np.ones(100), None, 2.0) == 100.0


def test_competitors_from_a_random_sample_are_scaled_to_the_map() -> None:
    z = np.zeros(1000)
    z[500] = 8.0  # the best match, in the scored window
    z[:100:2] = 7.0  # half of the sampled key frames compete
    sampled = np.arange(100)
    assert competitors(z, sampled, 2.0) == pytest.approx(500.0)
    assert competitors(np.full(5, np.nan), None, 2.0) == 5.0  # nothing finite: all compete


def test_the_weight_falls_as_the_square_root_of_the_competitors_with_a_floor() -> None:
    cfg = replace(CFG, informative_competitors=30.0, observation_weight_min=0.05)
    assert observation_weight(3.0, cfg) == 1.0
    assert observation_weight(30.0, cfg) == 1.0
    assert observation_weight(120.0, cfg) == pytest.approx(0.5)
    assert observation_weight(1e9, cfg) == pytest.approx(0.05)
    assert observation_weight(1e9, replace(cfg, informative_competitors=0.0)) == 1.0


def test_the_weight_scales_lambda_of_the_likelihood() -> None:
    z = np.array([0.0, 2.0, 4.0, 1.0])
    s = np.array([0.0, 2.0])
    full = log_likelihood(s, z, MODEL, CFG)
    half = log_likelihood(s, z, MODEL, CFG, weight=0.5)
    np.testing.assert_allclose(full, np.log(np.exp(0.3 * (np.array([0.0, 4.0]) - 4.0)) + 1e-3))
    np.testing.assert_allclose(half, np.log(np.exp(0.15 * (np.array([0.0, 4.0]) - 4.0)) + 1e-3))


# --------------------------------------------------------------------------- bland map stretches
def test_the_map_informativeness_is_the_texture_around_the_estimate_over_the_threshold() -> None:
    s = np.arange(10.0)
    tex = np.array([1.0, 1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 1.5, 1.5, 1.5])
    model = rf.RouteModel(s, 1.0, 1.0, keyframe_texture_rel=tex)
    cfg = replace(CFG, bland_texture_rel=0.8, bland_power=2.0)
    # five key frames around 4.0 (key frames 2–6) show 0.2: (0.2 / 0.8)² of the evidence
    assert map_informativeness(4.0, model, cfg) == pytest.approx((0.2 / 0.8) ** 2, rel=1e-12)
    # around 8.0 (key frames 6–9: the window is cut at the map's end): mean 1.175, above 0.8
    assert map_informativeness(8.0, model, cfg) == 1.0
    # around 1.0 (key frame 1): key frames 0–3, the window cut at the map's start; mean 0.6
    assert map_informativeness(1.0, model, cfg) == pytest.approx((0.6 / 0.8) ** 2, rel=1e-12)


def test_without_texture_figures_power_zero_or_no_estimate_the_map_says_nothing() -> None:
    tex = np.full(4, 0.01)
    bland = rf.RouteModel(MODEL.keyframe_s_m, 1.0, 1.0, keyframe_texture_rel=tex)
    assert map_informativeness(1.0, MODEL, CFG) == 1.0  # a map built without them
    assert map_informativeness(1.0, bland, replace(CFG, bland_power=0.0)) == 1.0
    assert map_informativeness(float("nan"), bland, CFG) == 1.0
    assert map_informativeness(1.0, bland, CFG) < 1e-6
