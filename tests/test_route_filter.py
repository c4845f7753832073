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
    st = rf.init_state(MODEL, rf.RouteFilterConfig(n_particles=20000), np.random.default_rng(0))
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
        ("n_particles", 1),
        ("likelihood_floor", 0.0),
        ("speed_max_rel", -1.0),
        ("resample_ess_fraction", 2.0),
        ("inject_speed_sigma_log", -0.1),
        ("inject_speed_floor", 0.0),
    ],
)
def test_invalid_parameters_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        replace(rf.RouteFilterConfig(), **{field: value}).validate()


def run_states(truth: np.ndarray, seed: int = 0, peak: float = 3.0, cfg=None) -> list[rf.Update]:
    """Like :func:`run`, but a NaN truth is a frame of another place (noise only)."""
    cfg = cfg or rf.RouteFilterConfig()
    rng = np.random.default_rng(seed)
    state = rf.init_state(MODEL, cfg, rng)
    out = []
    for t, s_true in enumerate(truth):
        parts = rf.predict(state, 1.0, MODEL, cfg, rng) if t else state.particles
        k = rng.normal(0, 1, M) if np.isnan(s_true) else peaked_scores(s_true, rng, peak)
        state, upd = rf.update(state, parts, rf.standard_scores(k, k), float(t), MODEL, cfg, rng)
        assert upd.converged == (upd.localization == "localized") == state.converged
        out.append(upd)
    return out


def test_initialisation_covers_both_directions_and_the_speed_range():
    cfg = rf.RouteFilterConfig(n_particles=20000)
    st = rf.init_state(MODEL, cfg, np.random.default_rng(0))
    v = st.particles[:, 1]
    assert 0.45 < np.mean(v < 0) < 0.55
    assert np.abs(v).min() >= cfg.speed_prior_min_rel - 1e-9
    assert np.abs(v).max() <= cfg.speed_prior_max_rel + 1e-9
    assert st.localization == "searching"


@pytest.mark.parametrize(
    ("name", "truth", "goal"),
    [
        ("backwards", 250.0 - np.arange(120) * 1.0, 0.9),
        ("three times the map's speed", 10.0 + np.arange(90) * 3.0, 0.9),
        ("a third of it", 100.0 + np.arange(120) / 3.0, 0.9),
        # A stop the filter is not told of costs the low-noise motion model a few frames at
        # each end of it: measured 0.88 (seed 3; 0.88-0.91 on seeds 0-4). A speed jump rate of
        # 0.05/s tracks it better (0.93-0.96) but lets a coasting mode dissolve on real data
        # (Nordland winter → summer [2435, 3435) 93.8 → 86.6 %, docs/localization.md). With
        # frames, the engine sees the stop: a standing camera holds the filter
        # (vizloc.route.stops, tests/test_stops.py).
        (
            "stopping for 20 frames",
            np.concatenate([60 + np.arange(40.0), np.full(20, 100.0), 100 + np.arange(40.0)]),
            0.85,
        ),
    ],
)
def test_the_filter_tracks_any_direction_and_speed(name, truth, goal):
    ups = run_states(truth, seed=3)
    first = next(i for i, u in enumerate(ups) if u.localization == "localized")
    assert first <= 20, name
    err = np.abs(np.array([u.estimate_s_m for u in ups]) - truth)
    assert np.mean(err[first:] <= 2.0) >= goal, name


def test_route_ends_are_not_sinks_and_leaving_the_map_is_said():
    # the vehicle drives off the end of the map (frames of unmapped places follow)
    truth = np.concatenate([240.0 + np.arange(60), np.full(60, np.nan)])
    cfg = rf.RouteFilterConfig()
    rng = np.random.default_rng(4)
    state = rf.init_state(MODEL, cfg, rng)
    ups, on_last = [], []
    for t, s_true in enumerate(truth):
        parts = rf.predict(state, 1.0, MODEL, cfg, rng) if t else state.particles
        k = rng.normal(0, 1, M) if np.isnan(s_true) else peaked_scores(s_true, rng)
        state, upd = rf.update(state, parts, rf.standard_scores(k, k), float(t), MODEL, cfg, rng)
        w = np.exp(upd.log_w)
        on_last.append(float(np.sum(w[np.abs(parts[:, 0] - MODEL.end_m) <= 1.0])))
        ups.append(upd)
    assert any(u.localization == "localized" for u in ups[:60])
    assert ups[62].outside_map or ups[62].localization != "localized"
    assert not any(u.localization == "localized" for u in ups[70:])
    assert all(u.localization == "lost" for u in ups[70:])
    assert max(on_last[70:]) < 0.2  # no pile-up on the last key frame


def test_off_the_map_the_filter_is_never_localized():
    for seed in range(3):
        ups = run_states(np.full(150, np.nan), seed=seed)
        assert sum(u.localization == "localized" for u in ups) == 0
        assert {u.localization for u in ups} == {"searching"}


def test_a_kidnap_is_noticed_within_three_steps_and_recovered_within_ten():
    truth = np.concatenate([20.0 + np.arange(60), 200.0 + np.arange(60)])
    for seed in range(3):
        ups = run_states(truth, seed=seed)
        err = np.abs(np.array([u.estimate_s_m for u in ups]) - truth)
        loc = np.array([u.localization == "localized" for u in ups])
        assert loc[50:60].sum() >= 8
        assert np.sum(loc[60:] & (err[60:] > 2.0)) <= 3, seed
        back = int(np.flatnonzero(err[60:] <= 2.0)[0])
        assert back <= 10, seed
        assert ups[61].localization in ("localized", "lost")


def test_the_mode_coasts_through_frames_that_match_many_places():
    """40 frames in which 200 of the 300 key frames match by chance and the true one does not
    (a featureless stretch): the frames' weight ω falls, and the mode rides its motion model
    through them instead of dissolving into the chance matches."""

    def held(cfg: rf.RouteFilterConfig, seed: int) -> float:
        rng = np.random.default_rng(seed)
        truth = 20.0 + np.arange(105)
        state = rf.init_state(MODEL, cfg, rng)
        err = []
        for t, s_true in enumerate(truth):
            parts = rf.predict(state, 1.0, MODEL, cfg, rng) if t else state.particles
            if 50 <= t < 90:
                k = rng.normal(0, 1, M)
                k[rng.choice(M, 200, replace=False)] += 3.0
            else:
                k = peaked_scores(s_true, rng)
            z = rf.standard_scores(k, k)
            state, upd = rf.update(state, parts, z, float(t), MODEL, cfg, rng)
            err.append(abs(upd.estimate_s_m - s_true))
        return float(np.mean(np.array(err[50:90]) <= 2.0))

    # 20 seeds: one seed's share moves by ±0.15 with its random stream
    cfg = rf.RouteFilterConfig()
    tempered = np.mean([held(cfg, seed) for seed in range(20)])
    plain = np.mean([held(replace(cfg, informative_competitors=0.0), seed) for seed in range(20)])
    assert tempered >= 0.85  # measured 0.875
    assert plain <= tempered - 0.05  # measured 0.79: without the weight the mode dissolves
