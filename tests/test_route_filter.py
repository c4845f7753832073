"""The route particle filter: global initialisation, tracking, robustness, kidnap recovery."""

from dataclasses import replace

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.route import filter as rf

M = 300
MODEL = rf.RouteModel(
    keyframe_s_m=np.arange(M, dtype=np.float64), nominal_speed_mps=1.0, keyframe_spacing_m=1.0
)


def peaked_scores(true_s: float, rng: np.random.Generator, peak: float = 3.0) -> np.ndarray:
    """K over the map: noise plus a bump at the true place."""
    s = MODEL.keyframe_s_m
    return rng.normal(0, 1, M) + peak * np.exp(-0.5 * ((s - true_s) / 1.0) ** 2)


def run(
    truth: np.ndarray, cfg: rf.RouteFilterConfig, seed: int = 0, peak: float = 3.0
) -> list[rf.Update]:
    rng = np.random.default_rng(seed)
    state = rf.init_state(MODEL, cfg, rng)
    out = []
    for t, s_true in enumerate(truth):
        parts = rf.predict(state, 1.0, MODEL, cfg, rng) if t else state.particles
        k = peaked_scores(s_true, rng, peak)
        z = rf.standard_scores(k, k)
        state, upd = rf.update(state, parts, z, float(t), MODEL, cfg, rng)
        out.append(upd)
    return out


def test_initialisation_is_uniform_over_the_whole_route():
    st = rf.init_state(MODEL, rf.RouteFilterConfig(particles=20000), np.random.default_rng(0))
    hist, _ = np.histogram(st.particles[:, 0], bins=10, range=(0, M - 1))
    assert hist.min() > 1700 and hist.max() < 2300
    assert np.allclose(np.exp(st.log_w).sum(), 1.0)
    assert not st.converged


def test_filter_converges_from_a_uniform_prior_and_tracks_within_two_metres():
    truth = 40.0 + np.arange(120) * 1.0
    ups = run(truth, rf.RouteFilterConfig())
    conv = next(i for i, u in enumerate(ups) if u.converged)
    assert conv <= 15
    err = np.abs(np.array([u.estimate_s_m for u in ups]) - truth)
    assert np.mean(err[conv:] <= 2.0) >= 0.95
    assert ups[-1].spread_m < 3.0


def test_a_frame_where_every_likelihood_is_minus_inf_keeps_the_filter_alive():
    cfg = rf.RouteFilterConfig()
    rng = np.random.default_rng(0)
    st = rf.init_state(MODEL, cfg, rng)
    z = np.full(M, -np.inf)
    st2, upd = rf.update(st, st.particles, z, 0.0, MODEL, cfg, rng)
    assert np.all(np.isfinite(st2.log_w)) and np.isfinite(upd.estimate_s_m) and np.isfinite(upd.ess)


def test_one_wrong_frame_does_not_kill_the_true_hypothesis():
    truth = 100.0 + np.arange(40) * 1.0
    cfg = rf.RouteFilterConfig()
    rng = np.random.default_rng(2)
    st = rf.init_state(MODEL, cfg, rng)
    for t, s in enumerate(truth):
        parts = rf.predict(st, 1.0, MODEL, cfg, rng) if t else st.particles
        # frame 30 strongly matches a place 150 m away
        k = peaked_scores(250.0 if t == 30 else s, rng, peak=8.0 if t == 30 else 3.0)
        st, upd = rf.update(st, parts, rf.standard_scores(k, k), float(t), MODEL, cfg, rng)
        if t >= 30:
            assert abs(upd.estimate_s_m - s) < 3.0, t


def test_kidnapped_vehicle_is_found_again_by_random_injection():
    truth = np.concatenate([20.0 + np.arange(60), 200.0 + np.arange(80)])
    ups = run(truth, rf.RouteFilterConfig(), seed=1)
    assert sum(u.injected for u in ups[60:]) > 0
    err = np.abs(np.array([u.estimate_s_m for u in ups]) - truth)
    assert np.all(err[-30:] < 3.0)


def test_subset_of_keyframes_is_scored_once_converged():
    cfg = rf.RouteFilterConfig()
    rng = np.random.default_rng(0)
    st = rf.init_state(MODEL, cfg, rng)
    assert rf.keyframes_to_score(st, MODEL, cfg, rng) == (None, None)
    parts = st.particles.copy()
    parts[:, 0] = rng.normal(150.0, 1.0, len(parts))
    conv = replace(st, particles=parts, converged=True)
    subset, random_part = rf.keyframes_to_score(conv, MODEL, cfg, rng)
    assert subset is not None and random_part is not None
    assert len(random_part) == cfg.subset_random
    assert set(random_part) <= set(subset)
    window = np.setdiff1d(subset, random_part)
    assert window.min() >= 130 and window.max() <= 170


def test_same_seed_same_updates():
    truth = 10.0 + np.arange(30)
    a = run(truth, rf.RouteFilterConfig(), seed=5)
    b = run(truth, rf.RouteFilterConfig(), seed=5)
    assert [u.estimate_s_m for u in a] == [u.estimate_s_m for u in b]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("particles", 1),
        ("likelihood_floor", 0.0),
        ("speed_max_rel", -1.0),
        ("resample_ess_fraction", 2.0),
    ],
)
def test_invalid_parameters_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        replace(rf.RouteFilterConfig(), **{field: value}).validate()
