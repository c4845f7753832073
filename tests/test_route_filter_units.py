"""The route filter's functions on small hand-built inputs, value for value.

tests/test_route_filter_mechanics.py checks each rule of the filter on a 300-key-frame map with
unit spacing and unit speed; here the map starts at 100 m, its key frames are 2 m apart and
the drive's speed is 1.5 m/s, so a spacing or a speed used the wrong way round (``/`` for
``*``) changes the numbers. Each test pins exact outputs: the bounds of every comparison on
both sides, and, where the filter draws random numbers, the documented equations evaluated
on the same draws (a generator of the same seed, drawn in the order the docstring of
:func:`vizloc.route.filter.predict` and :func:`~vizloc.route.filter._injected` lists them).
"""

from dataclasses import replace

import numpy as np
import pytest

from vizloc import pf
from vizloc.route import filter as rf
from vizloc.route import hypotheses as hyp
from vizloc.route.estimate import (
    NEW_MODE_MASS,
    estimate_mode,
    margin_m,
    own_mode_mass,
    top_matches,
)

KF = 100.0 + 2.0 * np.arange(51)  # 100 … 200 m, 2 m apart
MODEL = rf.RouteModel(keyframe_s_m=KF, nominal_speed_mps=1.5, keyframe_spacing_m=2.0)
V_MAX = 7.5  # speed_max_rel 5 × 1.5 m/s
MARGIN = 10.0  # outside_margin_kf 5 × 2 m
RADIUS = 6.0  # converged_radius_kf 3 × 2 m
CFG = rf.RouteFilterConfig(
    n_particles=16,
    speed_max_rel=5.0,
    outside_margin_kf=5.0,
    converged_radius_kf=3.0,
    agree_radius_kf=1.5,  # 3 m
    top_inject=4,
    speed_history=3,
    agree_frames=4,
)


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# --- the initial state -----------------------------------------------------------------


def test_prior_speeds_are_log_uniform_between_the_bounds_in_both_directions() -> None:
    cfg = replace(CFG, speed_prior_min_rel=0.5, speed_prior_max_rel=3.0, reverse_fraction=0.25)
    v = hyp.prior_speeds(4000, MODEL, cfg, _rng(1))
    mag = np.abs(v)
    for part in (mag[v > 0], mag[v < 0]):  # each direction over the whole range
        assert 0.75 <= part.min() < 0.76 and 4.45 < part.max() <= 4.5  # 0.5 … 3 × 1.5 m/s
    rel = np.log(mag / 1.5)  # uniform over [ln 0.5, ln 3]: its mean is the middle
    assert float(np.mean(rel)) == pytest.approx((np.log(0.5) + np.log(3.0)) / 2, abs=0.03)
    assert np.unique(mag).size == mag.size  # each particle draws its own
    assert float(np.mean(v < 0)) == pytest.approx(0.25, abs=0.02)
    assert set(np.sign(v).tolist()) == {-1.0, 1.0}


def test_the_initial_state_holds_no_history_and_uniform_weights() -> None:
    st = rf.init_state(MODEL, CFG, _rng(0))
    assert st.particles.shape == (16, 2)
    assert np.all((st.particles[:, 0] >= 100.0) & (st.particles[:, 0] <= 200.0))
    np.testing.assert_array_equal(st.log_w, np.full(16, -np.log(16)))
    assert st.converged is False and st.localization == "searching" and st.t_s is None
    assert st.recent is not None and st.recent.shape == (4, 3) and np.isnan(st.recent).all()
    assert st.recent_top is not None and st.recent_top.shape == (3, 5)
    assert np.isnan(st.recent_top).all()


def test_the_margin_is_in_key_frame_spacings() -> None:
    assert margin_m(MODEL, CFG) == MARGIN


# --- the motion model ------------------------------------------------------------------


def _state(particles: np.ndarray, log_w: np.ndarray | None = None) -> rf.FilterState:
    n = particles.shape[0]
    st = rf.init_state(MODEL, replace(CFG, n_particles=max(n, 10)), _rng(0))
    lw = np.full(n, -np.log(n)) if log_w is None else pf.log_normalize(log_w)
    return replace(st, particles=np.asarray(particles, dtype=np.float64), log_w=lw)


def _some_particles(n: int = 12) -> np.ndarray:
    s = np.linspace(120.0, 180.0, n)
    v = np.linspace(-3.0, 3.0, n)
    return np.stack([s, v], axis=1)


def test_predict_applies_the_documented_motion_model_to_each_particle() -> None:
    cfg = replace(
        CFG,
        speed_noise_log=0.1,
        speed_noise_rel=0.2,
        speed_jump_rate=0.4,
        speed_jump_rel=0.5,
        position_noise_kf=0.3,
    )
    p = _some_particles()
    dt, n = 1.5, p.shape[0]
    out = rf.predict(_state(p), dt, MODEL, cfg, _rng(7))
    # v' = v·exp(N(0, σ_log² dt)) + N(0, σ_v² dt) [+ N(0, σ_jump²) with probability r·dt]
    # s' = s + v' dt + N(0, σ_s² dt), with σ_v, σ_jump in v_map and σ_s in spacings
    g = _rng(7)
    log_noise = g.normal(0.0, 0.1 * np.sqrt(dt), n)
    add_noise = g.normal(0.0, 0.2 * 1.5 * np.sqrt(dt), n)
    jumps = g.random(n) < 0.4 * dt
    jump = g.normal(0.0, 0.5 * 1.5, n)
    v = np.clip(p[:, 1] * np.exp(log_noise) + add_noise + jumps * jump, -V_MAX, V_MAX)
    s = p[:, 0] + v * dt + g.normal(0.0, 1.0, n) * 0.3 * 2.0 * np.sqrt(dt)
    assert 0 < jumps.sum() < n  # some particles jumped, some did not
    np.testing.assert_allclose(out, np.stack([s, v], axis=1), rtol=0, atol=1e-12)


def test_predict_with_odometry_drives_each_particle_at_that_speed_in_its_own_direction() -> None:
    cfg = replace(CFG, odometry_noise_rel=0.1, position_noise_kf=0.25)
    p = _some_particles()
    p[3, 1] = 0.0  # standing still counts as forwards
    dt, n = 2.0, p.shape[0]
    out = rf.predict(_state(p), dt, MODEL, cfg, _rng(3), odometry_speed_mps=-2.0)
    g = _rng(3)
    direction = np.where(p[:, 1] < 0, -1.0, 1.0)
    v = direction * 2.0 + g.normal(0.0, 0.1 * 1.5, n)  # σ_odo in v_map
    s = p[:, 0] + v * dt + g.normal(0.0, 1.0, n) * 0.25 * 2.0 * np.sqrt(dt)
    assert direction[3] == 1.0
    np.testing.assert_allclose(out, np.stack([s, v], axis=1), rtol=0, atol=1e-12)


def test_predict_clips_the_speed_at_v_max_both_ways() -> None:
    cfg = replace(CFG, speed_noise_log=0.0, speed_noise_rel=0.0, speed_jump_rate=0.0)
    cfg = replace(cfg, position_noise_kf=0.0)
    p = np.array([[150.0, 30.0], [150.0, -30.0], [150.0, 7.0], [150.0, -7.0]])
    out = rf.predict(_state(p), 0.5, MODEL, cfg, _rng(0))
    np.testing.assert_array_equal(out[:, 1], [V_MAX, -V_MAX, 7.0, -7.0])
    np.testing.assert_array_equal(out[:, 0], 150.0 + 0.5 * out[:, 1])


def test_a_moving_cameras_step_lifts_slow_particles_to_the_least_speed_their_way() -> None:
    cfg = replace(CFG, speed_noise_log=0.0, speed_noise_rel=0.0, speed_jump_rate=0.0)
    cfg = replace(cfg, position_noise_kf=0.0, speed_min_rel=0.2)  # 0.3 m/s
    p = np.array([[150.0, 0.0], [150.0, 0.1], [150.0, -0.29], [150.0, 0.3], [150.0, -2.0]])
    out = rf.predict(_state(p), 1.0, MODEL, cfg, _rng(0), moving=True)
    np.testing.assert_allclose(out[:, 1], [0.3, 0.3, -0.3, 0.3, -2.0])  # 0 counts as forwards
    np.testing.assert_allclose(out[:, 0], 150.0 + out[:, 1])
    standing_possible = rf.predict(_state(p), 1.0, MODEL, cfg, _rng(0))  # not said to move
    np.testing.assert_array_equal(standing_possible[:, 1], p[:, 1])
    odometry = rf.predict(_state(p), 1.0, MODEL, cfg, _rng(0), 0.0, moving=True)
    assert np.abs(odometry[:, 1]).max() < 0.3  # an odometry's speed is taken as it is


def test_the_least_speed_must_lie_in_the_prior_range() -> None:
    from vizloc.errors import ConfigError

    with pytest.raises(ConfigError, match="speed_min_rel"):
        replace(CFG, speed_min_rel=0.5).validate()  # above speed_prior_min_rel 0.3
    with pytest.raises(ConfigError, match="speed_min_rel"):
        replace(CFG, speed_min_rel=-0.1).validate()


def test_a_particle_exactly_at_the_margin_stays_one_beyond_it_is_drawn_again() -> None:
    lo, hi = 100.0 - MARGIN, 200.0 + MARGIN
    p = np.array([[lo, 1.0], [hi, 1.0], [lo - 0.5, 1.0], [hi + 0.5, 1.0]])
    out = rf.predict(_state(p), 0.0, MODEL, CFG, _rng(0))
    np.testing.assert_array_equal(out[:2], p[:2])
    assert np.all((out[2:, 0] >= 100.0) & (out[2:, 0] <= 200.0))


def test_a_particle_drawn_again_under_odometry_drives_at_the_odometry_speed() -> None:
    cfg = replace(CFG, odometry_noise_rel=0.01)
    hi = 200.0 + MARGIN
    p = np.array([[150.0, 2.0], [hi + 0.5, 2.0]] * 20)  # every second one leaves the map
    out = rf.predict(_state(p), 0.0, MODEL, cfg, _rng(5), odometry_speed_mps=3.0)
    fresh = out[1::2]
    assert np.all((fresh[:, 0] >= 100.0) & (fresh[:, 0] <= 200.0))  # drawn over the route
    sigma = 0.01 * 1.5  # σ_odo in v_map
    np.testing.assert_array_less(np.abs(np.abs(fresh[:, 1]) - 3.0), 5 * sigma)
    assert (fresh[:, 1] < 0).any() and (fresh[:, 1] > 0).any()  # both directions, as drawn
    # without odometry a fresh particle takes the prior's speed (log-uniform 0.3–4 × v_map)
    free = rf.predict(_state(p), 0.0, MODEL, cfg, _rng(5))[1::2]
    assert np.std(np.abs(free[:, 1])) > 10 * sigma
    # an odometry speed beyond v_max: the fresh particles too are held to ±v_max
    fast = rf.predict(_state(p), 0.0, MODEL, cfg, _rng(5), odometry_speed_mps=2 * V_MAX)[1::2]
    assert np.abs(fast[:, 1]).max() == V_MAX
    assert (fast[:, 1] == -V_MAX).any() and (fast[:, 1] == V_MAX).any()


# --- which key frames are scored -------------------------------------------------------


def _localized(places: list[float], n: int = 16) -> rf.FilterState:
    s = np.repeat(np.asarray(places, dtype=np.float64), n // len(places))
    st = _state(np.stack([s, np.ones(s.size)], axis=1))
    return replace(st, converged=True, localization="localized")


@pytest.mark.parametrize(
    ("place", "margin_kf", "window"),
    [
        (100.0, 0.5, {0, 1}),  # at the first key frame, a window of ±1 (at least 1)
        (90.0, 1.0, {0, 1}),  # before the map: the first key frame holds it
        (200.0, 1.0, {49, 50}),  # at the last
        (150.5, 1.5, {24, 25, 26, 27, 28}),  # between key frames: the next one, ±2
    ],
)
def test_the_window_scored_is_the_key_frames_around_the_weight(
    place: float, margin_kf: float, window: set[int]
) -> None:
    cfg = replace(CFG, subset_margin_kf=margin_kf, subset_random=8)
    subset, random_part = rf.keyframes_to_score(_localized([place]), MODEL, cfg, _rng(2))
    assert subset is not None and random_part is not None
    assert set(subset.tolist()) == window | set(random_part.tolist())
    assert subset.dtype == np.int64 and random_part.size == 8


@pytest.mark.parametrize(("margin_kf", "scored_all"), [(8.0, True), (7.0, False)])
def test_half_an_odd_map_rounds_down(margin_kf: float, scored_all: bool) -> None:
    # 51 key frames: M // 2 = 25 = a window of 2·8 + 1 and 8 random ones
    cfg = replace(CFG, subset_margin_kf=margin_kf, subset_random=8)
    subset, _ = rf.keyframes_to_score(_localized([150.0]), MODEL, cfg, _rng(0))
    assert (subset is None) == scored_all


# --- the best matches ------------------------------------------------------------------


def test_the_top_matches_are_the_highest_z_best_first() -> None:
    g = _rng(5)
    for size in (1, 2, 3, 7, 20, 51, 300, 2000):
        for _ in range(20):
            z = g.normal(0.0, 1.0, size)
            for n in sorted({1, 2, 3, 10, size - 1, size, size + 1} - {0}):
                want = np.argsort(-z)[: min(n, size)]
                np.testing.assert_array_equal(top_matches(z, n), want)


def test_tied_top_matches_keep_one_order_whatever_sort_the_cpu_has() -> None:
    # Once localized most key frames are unscored (z = 0): ties are common, and which of them
    # make the top decides what is injected. NumPy's default sort orders ties by its algorithm
    # (and, with x86-simd-sort, by the CPU); the top keeps argpartition's order for them.
    g = _rng(6)
    for _ in range(300):
        size = int(g.integers(20, 300))
        n = int(g.integers(17, size))
        z = g.integers(0, 3, size).astype(float)
        got = top_matches(z, n).tolist()
        assert np.all(np.diff(z[got]) <= 0)
        parted = np.argpartition(-z, n - 1)[:n].tolist()
        for value in (2.0, 1.0, 0.0):
            assert [k for k in got if z[k] == value] == [k for k in parted if z[k] == value]


# --- the speeds three frames agree on --------------------------------------------------


def test_speed_candidates_are_exactly_the_confirmed_pairs() -> None:
    # a vehicle at 2 m/s through 124 (t=1), 126, 128 and 130 (t=4); 160 at t=4 with 157 at
    # t=3 implies 3 m/s, which no third frame confirms
    recent_top = np.array([[1.0, 124.0, 190.0], [2.0, 126.0, 100.0], [3.0, 128.0, 157.0]])
    s, v, dt = hyp.speed_candidates(np.array([130.0, 160.0]), 4.0, recent_top, MODEL, CFG)
    np.testing.assert_array_equal(s, [130.0, 130.0, 130.0])
    np.testing.assert_array_equal(v, [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(dt, [3.0, 2.0, 1.0])  # with 124 (t=1), 126 (t=2), 128 (t=3)


def test_a_confirmation_at_exactly_the_radius_counts_and_two_past_frames_suffice() -> None:
    # 130 at t=3: with 128 (t=2) it implies 2 m/s, which puts the vehicle at 126 at t=1,
    # where 123 lies exactly 3 m (the radius) away; with 123 it implies 3.5 m/s, 126.5 at t=2
    recent_top = np.array([[1.0, 123.0], [2.0, 128.0]])
    s, v, dt = hyp.speed_candidates(np.array([130.0]), 3.0, recent_top, MODEL, CFG)
    np.testing.assert_array_equal(s, [130.0, 130.0])
    np.testing.assert_array_equal(v, [3.5, 2.0])
    np.testing.assert_array_equal(dt, [2.0, 1.0])
    tighter = replace(CFG, agree_radius_kf=1.4)  # 2.8 m: only the 3.5 m/s pair is confirmed
    s, v, _ = hyp.speed_candidates(np.array([130.0]), 3.0, recent_top, MODEL, tighter)
    np.testing.assert_array_equal(v, [3.5])


def test_a_speed_of_exactly_v_max_is_a_candidate_and_no_more() -> None:
    recent_top = np.array([[1.0, 115.0], [2.0, 122.5]])
    s, v, _ = hyp.speed_candidates(np.array([130.0]), 3.0, recent_top, MODEL, CFG)
    np.testing.assert_array_equal(s, [130.0, 130.0])
    np.testing.assert_array_equal(v, [V_MAX, V_MAX])
    slower = replace(CFG, speed_max_rel=4.99)
    assert hyp.speed_candidates(np.array([130.0]), 3.0, recent_top, MODEL, slower)[0].size == 0


def test_a_moving_cameras_candidates_are_at_least_the_least_speed() -> None:
    # 130 matched at t=1, 2 and 3 (a bland key frame that matches everything): 0 m/s; and a
    # vehicle at 2 m/s through 124, 126, 128
    recent_top = np.array([[1.0, 130.0, 124.0], [2.0, 130.0, 126.0], [3.0, 130.0, 128.0]])
    _, v, _ = hyp.speed_candidates(np.array([130.0]), 4.0, recent_top, MODEL, CFG)
    assert 0.0 in v and 2.0 in v
    _, v, _ = hyp.speed_candidates(np.array([130.0]), 4.0, recent_top, MODEL, CFG, 0.3)
    assert 0.0 not in v and set(v.tolist()) == {2.0}


def test_no_history_or_no_matches_give_no_candidates() -> None:
    for s_now, recent in [(np.array([130.0]), None), (np.zeros(0), np.ones((3, 2)))]:
        s, v, dt = hyp.speed_candidates(s_now, 3.0, recent, MODEL, CFG)
        assert s.shape == (0,) and v.shape == (0,) and dt.shape == (0,)
    one_past = np.array([[np.nan, np.nan], [2.0, 128.0]])
    assert hyp.speed_candidates(np.array([130.0]), 3.0, one_past, MODEL, CFG)[0].size == 0


# --- injection -------------------------------------------------------------------------


def _recent_top_two_vehicles() -> np.ndarray:
    # two vehicles every frame confirms: at 2 m/s through 130 at t=4, at -1 m/s through 170
    return np.array(
        [[1.0, 124.0, 173.0], [2.0, 126.0, 172.0], [3.0, 128.0, 171.0]], dtype=np.float64
    )


def test_injection_starts_half_at_the_confirmed_speeds() -> None:
    cfg = replace(CFG, resample_speed_jitter_log=0.05)
    z = np.zeros(51)
    z[15], z[35] = 4.0, 3.0  # the best matches: 130 m and 170 m
    top = top_matches(z, 2)
    n = 41  # n // 2 = 20 data-driven
    cands = hyp.speed_candidates(KF[top], 4.0, _recent_top_two_vehicles(), MODEL, cfg)
    out = hyp.injected_particles(n, z, top, cands, MODEL, cfg, _rng(9))
    g = _rng(9)
    want = hyp.uniform_particles(n, MODEL, cfg, g)
    cand_s, cand_v = np.tile([130.0, 170.0], 3), np.tile([2.0, -1.0], 3)  # per past frame
    cand_dt = np.repeat([3.0, 2.0, 1.0], 2)  # t=1, 2, 3 against t=4
    pick = g.integers(0, 6, 20)  # a candidate each, uniformly
    v = cand_v[pick] * np.exp(g.normal(0.0, 0.05, 20))
    # a spacing's uncertainty over the pair's Δt: σ = 0.2 · 2 m / Δt
    v = v + g.normal(0.0, 1.0, 20) * (cfg.inject_speed_jitter_kf * 2.0 / cand_dt[pick])
    want[:20, 0] = cand_s[pick] + g.uniform(-0.5, 0.5, 20) * 2.0  # within half a spacing
    want[:20, 1] = v
    np.testing.assert_array_equal(out, want)
    assert set(cand_s[pick].tolist()) == {130.0, 170.0}


def test_injection_without_a_sequence_starts_at_the_best_matches_with_a_prior_speed() -> None:
    z = np.zeros(51)
    z[[5, 20, 40]] = [6.0, 3.0, 5.0]
    top = top_matches(z, 3)
    n = 31
    out = hyp.injected_particles(
        n, z, top, hyp.speed_candidates(KF[top], 4.0, None, MODEL, CFG), MODEL, CFG, _rng(4)
    )
    g = _rng(4)
    want = hyp.uniform_particles(n, MODEL, CFG, g)
    p = np.exp(CFG.likelihood_lambda * (z[top] - 6.0))  # ∝ exp(λ z)
    at = KF[top[g.choice(3, size=15, p=p / p.sum())]]
    want[:15, 0] = at + g.uniform(-0.5, 0.5, 15) * 2.0
    np.testing.assert_array_equal(out, want)


def test_after_a_fix_injection_draws_the_sequences_by_the_modes_speed() -> None:
    cfg = replace(CFG, resample_speed_jitter_log=0.05)
    z = np.zeros(51)
    z[15], z[35] = 4.0, 3.0  # the best matches: 130 m (at 2 m/s) and 170 m (at -1 m/s)
    top = top_matches(z, 2)
    cands = hyp.speed_candidates(KF[top], 4.0, _recent_top_two_vehicles(), MODEL, cfg)
    out = hyp.injected_particles(41, z, top, cands, MODEL, cfg, _rng(9), speed_mps=1.6)
    g = _rng(9)
    want = hyp.uniform_particles(41, MODEL, cfg, g)
    cand_s, cand_v = np.tile([130.0, 170.0], 3), np.tile([2.0, -1.0], 3)
    cand_dt = np.repeat([3.0, 2.0, 1.0], 2)
    # the mode drives at 1.6 m/s: exp(-½ (ln(2 / 1.6) / 0.2)²) + 0.05, and the floor only for
    # the vehicle driving the other way
    p = np.where(cand_v > 0, np.exp(-0.5 * (np.log(2.0 / 1.6) / 0.2) ** 2), 0.0) + 0.05
    pick = g.choice(6, size=20, p=p / p.sum())
    v = cand_v[pick] * np.exp(g.normal(0.0, 0.05, 20))
    v = v + g.normal(0.0, 1.0, 20) * (cfg.inject_speed_jitter_kf * 2.0 / cand_dt[pick])
    want[:20, 0] = cand_s[pick] + g.uniform(-0.5, 0.5, 20) * 2.0
    want[:20, 1] = v
    np.testing.assert_array_equal(out, want)
    assert float(np.mean(cand_s[pick] == 130.0)) >= 0.8  # 0.61 / 0.66 of the draws' weight
    # the mode going the other way at 1 m/s picks the other vehicle
    back = hyp.injected_particles(41, z, top, cands, MODEL, cfg, _rng(9), speed_mps=-1.0)
    assert float(np.mean(np.abs(back[:20, 0] - 170.0) <= 1.0)) >= 0.9


def test_after_a_fix_a_best_match_without_a_sequence_takes_the_modes_speed() -> None:
    z = np.zeros(51)
    z[[5, 20, 40]] = [6.0, 3.0, 5.0]
    top = top_matches(z, 3)
    cands = hyp.speed_candidates(KF[top], 4.0, None, MODEL, CFG)
    out = hyp.injected_particles(31, z, top, cands, MODEL, CFG, _rng(4), speed_mps=-1.5)
    g = _rng(4)
    want = hyp.uniform_particles(31, MODEL, CFG, g)
    p = np.exp(CFG.likelihood_lambda * (z[top] - 6.0))
    at = KF[top[g.choice(3, size=15, p=p / p.sum())]]
    want[:15, 1] = -1.5 * np.exp(g.normal(0.0, CFG.inject_speed_sigma_log, 15))
    want[:15, 0] = at + g.uniform(-0.5, 0.5, 15) * 2.0
    np.testing.assert_array_equal(out, want)


def test_the_modes_speed_is_not_kept_when_off_standing_or_unknown() -> None:
    z = np.zeros(51)
    z[15], z[35] = 4.0, 3.0
    top = top_matches(z, 2)
    cands = hyp.speed_candidates(KF[top], 4.0, _recent_top_two_vehicles(), MODEL, CFG)
    plain = hyp.injected_particles(41, z, top, cands, MODEL, CFG, _rng(9))
    off = replace(CFG, inject_speed_sigma_log=0.0)
    for cfg, speed in ((off, 1.6), (CFG, 0.0), (CFG, float("nan")), (CFG, None)):
        out = hyp.injected_particles(41, z, top, cands, MODEL, cfg, _rng(9), speed_mps=speed)
        np.testing.assert_array_equal(out, plain)


def test_injection_at_very_high_z_does_not_overflow() -> None:
    z = np.zeros(51)
    z[[5, 6]] = [3000.0, 2999.0]
    top = top_matches(z, 2)
    out = hyp.injected_particles(
        20, z, top, hyp.speed_candidates(KF[top], 4.0, None, MODEL, CFG), MODEL, CFG, _rng(4)
    )
    assert np.all(np.abs(out[:10, 0] - 111.0) <= 2.0) and np.isfinite(out).all()


def test_injection_without_matches_is_uniform() -> None:
    z = np.zeros(51)
    for z_clean, top in [(None, np.array([3])), (z, np.zeros(0, dtype=np.int64))]:
        cands = hyp.speed_candidates(KF[top], 4.0, _recent_top_two_vehicles(), MODEL, CFG)
        out = hyp.injected_particles(10, z_clean, top, cands, MODEL, CFG, _rng(1))
        np.testing.assert_array_equal(out, hyp.uniform_particles(10, MODEL, CFG, _rng(1)))


# --- the history rows ------------------------------------------------------------------


def test_shifted_drops_the_oldest_row_and_pads_the_new_one() -> None:
    rows = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(
        rf._shifted(rows, np.array([7.0, 8.0]), (2, 3)), [[4.0, 5.0, 6.0], [7.0, 8.0, np.nan]]
    )
    np.testing.assert_array_equal(
        rf._shifted(rows, np.arange(5.0), (2, 3)), [[4.0, 5.0, 6.0], [0.0, 1.0, 2.0]]
    )
    for old in (None, np.ones((3, 3))):  # none yet, or of another shape: start afresh
        out = rf._shifted(old, np.array([7.0]), (2, 3))
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, [[np.nan] * 3, [7.0, np.nan, np.nan]])


# --- the localization state ------------------------------------------------------------


def test_localized_at_exactly_every_bound() -> None:
    # 5 m/s through 125 at t=3; the first estimate exactly 3 m (the agreement radius) off that
    # line; the mean fit exactly fit_min_z (2.0), this frame's exactly fit_now_min_z (0.5)
    recent = np.array([[0.0, 113.0, 2.5], [1.0, 115.0, 2.5], [2.0, 120.0, 2.5], [3.0, 125.0, 0.5]])
    loc = rf._localization
    assert loc("searching", 0.6, False, recent, 5.0, MODEL, CFG) == ("localized", 2.0)
    off = recent.copy()
    off[0, 1] = 113.01
    assert loc("searching", 0.6, False, off, 5.0, MODEL, CFG)[0] == "searching"
    state, fit = loc("lost", 0.6, False, np.r_[recent[:3], [[3.0, 125.0, np.nan]]], 5.0, MODEL, CFG)
    assert state == "lost" and np.isnan(fit)


def test_a_lost_fix_comes_back_only_on_this_frames_word() -> None:
    # the window's mean fit is high (the frames before a kidnap), this frame's z at the
    # estimate is only fit_now_min_z: enough for a first fix, not to take a lost one back
    recent = np.array([[0.0, 110.0, 4.0], [1.0, 115.0, 4.0], [2.0, 120.0, 4.0], [3.0, 125.0, 0.5]])
    loc = rf._localization
    assert loc("searching", 0.9, False, recent, 5.0, MODEL, CFG)[0] == "localized"
    assert loc("localized", 0.9, False, recent, 5.0, MODEL, CFG)[0] == "localized"
    assert loc("lost", 0.9, False, recent, 5.0, MODEL, CFG)[0] == "lost"
    now = recent.copy()
    now[-1, 2] = CFG.relocalize_now_min_z  # this frame matches at the estimate again
    assert loc("lost", 0.9, False, now, 5.0, MODEL, CFG)[0] == "localized"
    off = replace(CFG, relocalize_now_min_z=0.0)  # never below fit_now_min_z
    assert loc("lost", 0.9, False, recent, 5.0, MODEL, off)[0] == "localized"
    recent[-1, 2] = 0.49
    assert loc("lost", 0.9, False, recent, 5.0, MODEL, off)[0] == "lost"


# --- one update ------------------------------------------------------------------------

NO_INJECT = replace(CFG, inject_min_fraction=0.0, max_inject_fraction=0.0)
ALL_NAN = np.full(51, np.nan)  # a frame with no finite score: the likelihood is flat (0)


def _spread_particles(n: int = 16) -> np.ndarray:
    return np.stack([np.linspace(105.0, 195.0, n), np.linspace(-4.0, 4.0, n) + 0.25], axis=1)


def test_update_weights_by_the_likelihood_with_the_samples_evidence_weight() -> None:
    cfg = replace(NO_INJECT, informative_competitors=5.0)
    p = _spread_particles()
    st = _state(p, np.linspace(0.0, 1.0, 16))
    z = np.zeros(51)
    z[:20] = 6.0  # 20 key frames match as well as the best; all 10 sampled ones do
    sampled = np.arange(10)
    _, upd = rf.update(st, p, z, 1.0, MODEL, cfg, _rng(0), sampled=sampled)
    assert upd.weight == np.sqrt(5.0 / 51.0)  # the sample's share (1) × 51 competitors
    _, full = rf.update(st, p, z, 1.0, MODEL, cfg, _rng(0))
    assert full.weight == np.sqrt(5.0 / 20.0)
    searching = replace(cfg, likelihood_lambda=cfg.search_lambda)  # no fix yet: the sharper λ
    ll = rf.log_likelihood(p[:, 0], z, MODEL, searching, upd.weight)
    np.testing.assert_allclose(upd.log_w, pf.log_normalize(st.log_w + ll), rtol=0, atol=1e-12)
    assert upd.mean_likelihood == pytest.approx(np.mean(np.exp(ll)) / (1.0 + 1e-3), rel=1e-12)
    flat, _ = rf.update(st, p, np.zeros(51), 1.0, MODEL, cfg, _rng(0))
    assert flat.w_slow == flat.w_fast == pytest.approx(1.0, rel=1e-12)  # the best possible


def test_a_mode_of_its_own_holds_twice_the_uniform_share_on_a_short_map() -> None:
    # 51 key frames 2 m apart: a window of 12 m in 120 (the map and its margins), 0.1 uniform
    assert own_mode_mass(MODEL, NO_INJECT) == pytest.approx(NEW_MODE_MASS)
    short = rf.RouteModel(np.arange(20.0), 1.0, 1.0)  # 6 m in 29: the prior alone holds 0.21
    assert own_mode_mass(short, NO_INJECT) == pytest.approx(2 * 6 / 29)
    long = rf.RouteModel(np.arange(3000.0), 1.0, 1.0)
    assert own_mode_mass(long, NO_INJECT) == NEW_MODE_MASS


@pytest.mark.parametrize(
    ("localization", "search_steps", "search_lambda", "lam"),
    [
        ("searching", 0, 0.5, 0.5),
        ("searching", 19, 0.5, 0.5),  # the 20th step of the search
        ("searching", 20, 0.5, 0.3),  # a long search may be off the map: the gentler λ
        ("lost", 0, 0.5, 0.3),  # after a fix: the gentler λ, so a coasting mode holds
        ("localized", 0, 0.5, 0.3),
        ("searching", 0, 0.0, 0.3),  # 0: likelihood_lambda throughout
    ],
)
def test_the_likelihood_is_sharper_over_the_first_steps_of_the_search(
    localization: str, search_steps: int, search_lambda: float, lam: float
) -> None:
    cfg = replace(
        NO_INJECT, likelihood_lambda=0.3, search_lambda=search_lambda, search_lambda_steps=20
    )
    p = _spread_particles()
    z = np.zeros(51)
    z[30] = 5.0
    st = replace(_state(p), localization=localization, search_steps=search_steps)
    new, upd = rf.update(st, p, z, 1.0, MODEL, cfg, _rng(0))
    # a step of the search counts (the first fix may come with it), any other does not
    assert new.search_steps == search_steps + (localization == "searching")
    ll = rf.log_likelihood(p[:, 0], z, MODEL, replace(cfg, likelihood_lambda=lam), upd.weight)
    np.testing.assert_allclose(upd.log_w, pf.log_normalize(st.log_w + ll), rtol=0, atol=1e-12)
    other = rf.log_likelihood(p[:, 0], z, MODEL, replace(cfg, likelihood_lambda=0.8 - lam), 1.0)
    assert not np.allclose(ll, other)  # the two λ give different weights here


def test_a_mode_over_a_bland_stretch_of_the_map_weighs_the_frame_less() -> None:
    # key frames 130–150 m show a fifth of the map's median texture (a snowed-in plain)
    tex = np.where((KF >= 130.0) & (KF <= 150.0), 0.2, 1.0)
    bland = replace(MODEL, keyframe_texture_rel=tex)
    cfg = replace(NO_INJECT, bland_texture_rel=1.0, bland_power=1.0)
    p = _spread_particles()
    z = np.zeros(51)
    z[5] = 6.0  # one distinct match: ω = 1 from the frame itself
    recent = np.full((cfg.agree_frames, 3), np.nan)
    st = replace(_state(p), recent=recent.copy(), localization="localized")
    st.recent[-1] = [0.0, 140.0, 3.0]  # the last estimate: in the bland stretch
    _, upd = rf.update(st, p, z, 1.0, bland, cfg, _rng(0))
    assert upd.weight == pytest.approx(0.2, rel=1e-12)
    ll = rf.log_likelihood(p[:, 0], z, bland, cfg, upd.weight)
    np.testing.assert_allclose(upd.log_w, pf.log_normalize(st.log_w + ll), rtol=0, atol=1e-12)
    far = replace(st, recent=recent.copy())
    far.recent[-1] = [0.0, 190.0, 3.0]  # a textured stretch: the frame counts in full
    assert rf.update(far, p, z, 1.0, bland, cfg, _rng(0))[1].weight == 1.0
    # before the first fix there is no mode to keep
    searching = replace(st, localization="searching")
    assert rf.update(searching, p, z, 1.0, bland, cfg, _rng(0))[1].weight == 1.0
    floor = replace(cfg, bland_power=20.0)  # never below the floor of ω
    assert rf.update(st, p, z, 1.0, bland, floor, _rng(0))[1].weight == cfg.observation_weight_min


def test_a_sequence_match_elsewhere_that_outscores_the_mode_twice_lifts_the_bland_factor() -> None:
    # the mode at 140 m over a plainish stretch (half the median texture: ω × 0.5, above its
    # floor); a vehicle seen at 174, 176 and 178 m (t = 1–3) is best matched at 180 m now (z 6)
    tex = np.where((KF >= 130.0) & (KF <= 150.0), 0.5, 1.0)
    plain = replace(MODEL, keyframe_texture_rel=tex)
    cfg = replace(CFG, bland_texture_rel=1.0, bland_power=1.0, alternative_z=3.0)
    cfg = replace(cfg, inject_min_fraction=0.0, max_inject_fraction=0.5)
    p = _spread_particles()
    z = np.zeros(51)
    z[40] = 6.0  # 180 m
    z[20] = 2.9  # 140 m, the mode's key frame: 3.1 below the match elsewhere
    recent = np.full((cfg.agree_frames, 3), np.nan)
    recent[-1] = [3.0, 140.0, 3.0]
    recent_top = np.full((3, 5), np.nan)
    recent_top[:, 0], recent_top[:, 1] = [1.0, 2.0, 3.0], [174.0, 176.0, 178.0]
    st = replace(_state(p), recent=recent, recent_top=recent_top, localization="lost")
    once, upd = rf.update(st, p, z, 4.0, plain, cfg, _rng(0))
    assert once.alternative_steps == 1 and upd.weight == pytest.approx(0.5, rel=1e-12)
    twice, upd = rf.update(replace(st, alternative_steps=1), p, z, 4.0, plain, cfg, _rng(0))
    assert twice.alternative_steps == 2 and upd.weight == 1.0
    assert upd.injected == 8  # max_inject_fraction of the 16, whatever w_fast / w_slow say
    ll = rf.log_likelihood(p[:, 0], z, plain, cfg, 1.0)
    np.testing.assert_allclose(upd.log_w, pf.log_normalize(st.log_w + ll), rtol=0, atol=1e-12)
    # the count goes on while the match does
    assert rf.update(twice, p, z, 4.0, plain, cfg, _rng(0))[0].alternative_steps == 3
    # without it, the lift holds while the filter stays lost, alternative_hold (5) steps more
    other = np.zeros(51)
    other[5] = 6.0  # a distinct frame at 110 m, which no sequence confirms
    for before, after, weight in [(2, 3, 1.0), (6, 7, 1.0), (7, 0, 0.5)]:
        new, upd = rf.update(
            replace(st, alternative_steps=before), p, other, 4.0, plain, cfg, _rng(0)
        )
        assert new.alternative_steps == after and upd.weight == pytest.approx(weight, rel=1e-12)
        assert upd.injected == (8 if after else 0)
    fixed = replace(st, alternative_steps=2, localization="localized")  # a fix ends it
    new, upd = rf.update(fixed, p, other, 4.0, plain, cfg, _rng(0))
    assert new.alternative_steps == 0 and upd.weight == pytest.approx(0.5, rel=1e-12)

    def steps(
        state: rf.FilterState, zz: np.ndarray, model: rf.RouteModel, c: rf.RouteFilterConfig = cfg
    ) -> int:
        return rf.update(replace(state, alternative_steps=1), p, zz, 4.0, model, c, _rng(0))[
            0
        ].alternative_steps

    near = z.copy()
    near[20] = 3.1  # the mode's key frame within alternative_z of the match: no alternative
    assert steps(st, near, plain) == 0
    low = z.copy()
    low[40] = 2.9  # below alternative_z
    assert steps(st, low, plain) == 0
    no_sequence = replace(st, recent_top=np.full((3, 5), np.nan))  # one frame's match only
    assert steps(no_sequence, z, plain) == 0
    floor = replace(MODEL, keyframe_texture_rel=np.where(tex < 1.0, 0.05, 1.0))
    assert steps(st, z, floor) == 0  # a snowed-in plain: chance sequences score so
    assert steps(replace(st, localization="searching"), z, plain) == 0  # no mode yet
    off = replace(cfg, alternative_steps=0)
    assert steps(st, z, plain, off) == 0
    assert rf.update(st, p, z, 4.0, plain, off, _rng(0))[1].weight == pytest.approx(0.5)


def test_before_the_first_fix_the_best_match_is_reported() -> None:
    p = _spread_particles(96)
    z = np.zeros(51)
    z[[30, 10]] = [3.0, 2.0]
    st = _state(p)
    new, upd = rf.update(st, p, z, 1.0, MODEL, NO_INJECT, _rng(0))
    assert upd.estimate_s_m == 160.0 and upd.localization == "searching"
    assert new.localization == "searching" and not upd.outside_map
    assert upd.mass < NEW_MODE_MASS  # no hypothesis of its own yet
    lost = replace(st, localization="lost")  # after a fix: the particles' estimate
    _, upd = rf.update(lost, p, z, 1.0, MODEL, NO_INJECT, _rng(0))
    assert upd.estimate_s_m != 160.0 and upd.localization == "lost"
    np.testing.assert_array_equal(
        estimate_mode(p, upd.log_w, MODEL, NO_INJECT)[0], upd.estimate_s_m
    )


def test_before_the_first_fix_a_mode_of_its_own_is_reported() -> None:
    # 2 of 8 particles at 150 m, the others each alone in their window: a mode of 0.25
    s = np.r_[150.0, 150.0, 102.0, 118.0, 134.0, 166.0, 182.0, 198.0]
    p = np.stack([s, np.ones(8)], axis=1)
    z = np.where(np.arange(51) == 40, 5.0, 0.0)  # 180 m: z at the particles is 0
    _, upd = rf.update(_state(p), p, z, 1.0, MODEL, NO_INJECT, _rng(0))
    assert upd.mass == pytest.approx(0.25) and upd.estimate_s_m == 150.0
    assert upd.localization == "searching"
    # one of them at 150 m: each window holds 1/7 < NEW_MODE_MASS, so the best match
    _, below = rf.update(_state(p[1:]), p[1:], z, 1.0, MODEL, NO_INJECT, _rng(0))
    assert below.mass < NEW_MODE_MASS and below.estimate_s_m == 180.0


@pytest.mark.parametrize(
    ("place", "outside"), [(100.0, False), (200.0, False), (95.0, True), (205.0, True)]
)
def test_outside_the_map_means_beyond_an_end_and_is_never_localized(
    place: float, outside: bool
) -> None:
    cfg = replace(NO_INJECT, fit_min_z=0.0, fit_now_min_z=0.0, relocalize_now_min_z=0.0)
    p = np.stack([np.full(16, place), np.ones(16)], axis=1)
    recent = np.stack([np.arange(4.0) - 1.0, place - 3.0 + np.arange(4.0), np.zeros(4)], axis=1)
    st = replace(_state(p), localization="localized", converged=True, recent=recent, t_s=2.0)
    new, upd = rf.update(st, p, np.zeros(51), 3.0, MODEL, cfg, _rng(0))
    assert upd.estimate_s_m == place and upd.mass == 1.0
    assert upd.outside_map is outside
    assert upd.localization == new.localization == ("lost" if outside else "localized")
    assert upd.converged is new.converged is (not outside)


def test_a_vehicle_that_left_the_map_stays_beyond_that_end_until_it_is_localized_again() -> None:
    cfg = replace(NO_INJECT, fit_min_z=0.0, fit_now_min_z=0.0, relocalize_now_min_z=0.0)
    recent = np.stack([np.arange(4.0) - 1.0, 202.0 + np.arange(4.0), np.zeros(4)], axis=1)
    beyond = np.stack([np.full(16, 206.0), np.ones(16)], axis=1)
    st = replace(_state(beyond), localization="localized", converged=True, recent=recent, t_s=2.0)
    new, upd = rf.update(st, beyond, np.zeros(51), 3.0, MODEL, cfg, _rng(0))
    assert new.left_map == 1 and upd.outside_map and upd.estimate_s_m == 206.0
    assert upd.localization == "lost"
    # the particles that followed it are gone (drawn again over the route): the step says the
    # vehicle is beyond the end and reports the end, while nothing is localized
    gone = np.stack([np.linspace(101.0, 199.0, 16), np.ones(16)], axis=1)
    new, upd = rf.update(replace(new, particles=gone), gone, np.zeros(51), 4.0, MODEL, cfg, _rng(0))
    assert new.left_map == 1 and upd.outside_map and upd.estimate_s_m == 200.0
    assert upd.localization == "lost" and upd.mass < 0.2
    # a new mode on the map (a kidnap at the map's end) is reported where it is, the vehicle
    # no longer beyond the end, before it is a fix
    mode = np.r_[np.full(4, 150.0), np.linspace(101.0, 199.0, 12)]
    inside = np.stack([mode, np.ones(16)], axis=1)
    new, upd = rf.update(
        replace(new, particles=inside), inside, np.zeros(51), 4.5, MODEL, cfg, _rng(0)
    )
    assert new.left_map == 1 and not upd.outside_map and upd.localization == "lost"
    assert upd.mass >= 0.2 and abs(upd.estimate_s_m - 150.0) < 6.0
    # localized again on the map: on the map
    on = np.stack([np.full(16, 160.0), np.ones(16)], axis=1)
    again = np.stack([np.arange(4.0) + 2.0, 157.0 + np.arange(4.0), np.full(4, 3.0)], axis=1)
    st = replace(new, particles=on, recent=again, t_s=5.0)
    new, upd = rf.update(st, on, np.zeros(51), 6.0, MODEL, cfg, _rng(0))
    assert upd.localization == "localized" and new.left_map == 0 and not upd.outside_map
    assert upd.estimate_s_m == 160.0


def test_the_start_is_an_end_too_and_only_a_fix_leaves_the_map() -> None:
    cfg = replace(NO_INJECT, fit_min_z=0.0, fit_now_min_z=0.0, relocalize_now_min_z=0.0)
    before = np.stack([np.full(16, 95.0), -np.ones(16)], axis=1)
    recent = np.stack([np.arange(4.0) - 1.0, 98.0 - np.arange(4.0), np.zeros(4)], axis=1)
    fix = replace(_state(before), localization="localized", recent=recent, t_s=2.0)
    new, upd = rf.update(fix, before, np.zeros(51), 3.0, MODEL, cfg, _rng(0))
    assert new.left_map == -1 and upd.outside_map and upd.estimate_s_m == 95.0
    gone = np.stack([np.linspace(101.0, 199.0, 16), np.ones(16)], axis=1)
    _, upd = rf.update(replace(new, particles=gone), gone, np.zeros(51), 4.0, MODEL, cfg, _rng(0))
    assert upd.outside_map and upd.estimate_s_m == 100.0
    # a mode in the margin before a first fix, or while lost, is no vehicle that left
    for previous in ("searching", "lost"):
        st = replace(fix, localization=previous)
        new, upd = rf.update(st, before, np.zeros(51), 3.0, MODEL, cfg, _rng(0))
        assert new.left_map == 0 and upd.localization == previous


def test_an_update_records_the_step_in_the_state() -> None:
    p = np.stack([np.full(16, 130.0), np.full(16, 2.0)], axis=1)
    recent = np.array([[-1.0, 122.0, 4.0], [0.0, 124.0, 4.0], [1.0, 126.0, 4.0], [2.0, 128.0, 4.0]])
    recent_top = np.array([[0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 5.0, 6.0, 7.0, 8.0], [2.0] * 5])
    st = replace(_state(p), localization="lost", recent=recent, recent_top=recent_top, t_s=2.0)
    z = np.zeros(51)
    z[[15, 3, 7, 30]] = [4.0, 3.0, 2.0, 1.0]
    new, upd = rf.update(st, p, z, 3.0, MODEL, NO_INJECT, _rng(0))
    assert upd.localization == new.localization == "localized" and upd.converged and new.converged
    assert upd.fit_z == 4.0 and upd.speed_mps == 2.0 and upd.estimate_s_m == 130.0
    assert new.t_s == 3.0
    np.testing.assert_array_equal(new.recent, np.r_[recent[1:], [[3.0, 130.0, 4.0]]])
    np.testing.assert_array_equal(
        new.recent_top, np.r_[recent_top[1:], [[3.0, 130.0, 106.0, 114.0, 160.0]]]
    )


def test_a_frame_without_a_finite_score_moves_nothing_and_draws_nothing() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0)  # ESS exactly N: not below it
    p = _spread_particles()
    st = _state(p)
    rng = _rng(0)
    before = rng.bit_generator.state
    new, upd = rf.update(st, p, ALL_NAN, 1.0, MODEL, cfg, rng)
    assert rng.bit_generator.state == before
    assert not upd.resampled and upd.ess == 16.0 and upd.injected == 0
    np.testing.assert_array_equal(new.particles, p)
    np.testing.assert_array_equal(new.log_w, st.log_w)
    assert np.isnan(upd.fit_z) and upd.localization == "searching"
    assert upd.estimate_s_m == estimate_mode(p, st.log_w, MODEL, cfg)[0]
    assert new.recent_top is not None
    np.testing.assert_array_equal(new.recent_top[-1], [1.0] + [np.nan] * 4)


def test_without_resampling_or_injection_the_updated_weights_are_kept_as_they_are() -> None:
    p = _spread_particles()
    st = _state(p, np.linspace(0.0, 0.3, 16))
    g = _rng(8)
    for _ in range(20):
        z = g.normal(0.0, 2.0, 51)
        new, upd = rf.update(
            st, p, z, 1.0, MODEL, replace(NO_INJECT, resample_ess_fraction=0.01), g
        )
        assert not upd.resampled and upd.injected == 0
        np.testing.assert_array_equal(new.log_w, upd.log_w)


@pytest.mark.parametrize("share", [1 / 16, 0.5])
def test_exactly_the_injected_count_of_particles_is_replaced(share: float) -> None:
    cfg = replace(CFG, inject_min_fraction=share, max_inject_fraction=share)
    cfg = replace(cfg, resample_ess_fraction=0.01, resample_speed_jitter_log=0.0)
    cfg = replace(cfg, inject_speed_jitter_kf=0.0)
    p = _spread_particles()
    st = replace(_state(p), recent_top=_recent_top_two_vehicles())
    z = np.zeros(51)
    z[15] = 6.0  # one distinctive match (ω = 1) at 130 m, where a vehicle drives at 2 m/s
    new, upd = rf.update(st, p, z, 4.0, MODEL, cfg, _rng(3))
    k = int(share * 16)
    assert upd.injected == k and upd.weight == 1.0
    changed = np.any(new.particles != p, axis=1)
    assert int(changed.sum()) == k and np.isfinite(new.particles).all()
    fresh = new.particles[changed]
    at_match = np.abs(fresh[:, 0] - 130.0) <= 1.0
    assert int(at_match.sum()) >= k // 2
    np.testing.assert_array_equal(fresh[at_match, 1][: k // 2], 2.0)  # the sequence's speed


def test_resampling_jitters_the_second_copies_within_v_max_both_ways() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0, resample_speed_jitter_log=0.05)
    p = _spread_particles()
    p[3], p[11] = [130.0, 7.4], [160.0, -7.4]
    log_w = np.full(16, -200.0)
    log_w[[3, 11]] = 0.0
    st = _state(p, log_w)
    new, upd = rf.update(st, p, ALL_NAN, 1.0, MODEL, cfg, _rng(6))
    g = _rng(6)
    idx = pf.systematic_resample(st.log_w, g)
    dup = np.r_[False, idx[1:] == idx[:-1]]
    want = p[idx].copy()
    want[dup, 1] = np.clip(
        want[dup, 1] * np.exp(g.normal(0.0, 0.05, int(dup.sum()))), -V_MAX, V_MAX
    )
    assert upd.resampled and int(np.sum(~dup)) == 2  # one first copy of each
    np.testing.assert_array_equal(new.particles, want)
    assert {V_MAX, -V_MAX} <= set(new.particles[:, 1].tolist())  # clipped on both sides


def test_resampling_without_jitter_copies_even_a_particle_beyond_v_max() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0, resample_speed_jitter_log=0.0)
    p = _spread_particles()
    p[5, 1] = 9.0
    log_w = np.full(16, -200.0)
    log_w[5] = 0.0
    new, upd = rf.update(_state(p, log_w), p, ALL_NAN, 1.0, MODEL, cfg, _rng(6))
    assert upd.resampled
    np.testing.assert_array_equal(new.particles, np.tile(p[5], (16, 1)))


# --- the estimate ----------------------------------------------------------------------


def _est(
    s: list[float], w: list[float] | None = None, v: list[float] | None = None
) -> tuple[float, float, float, float]:
    pos = np.asarray(s, dtype=np.float64)
    speeds = np.ones(pos.size) if v is None else np.asarray(v, dtype=np.float64)
    log_w = np.zeros(pos.size) if w is None else np.log(np.asarray(w, dtype=np.float64))
    return estimate_mode(np.stack([pos, speeds], axis=1), log_w, MODEL, CFG)


# The map and its margins span 90 … 210 m: 20 bins of 6 m (the radius). The estimate is the
# weighted mean inside the heaviest pair of adjacent bins, refined once to the weighted mean
# within the radius of it; the mass, the speed and (within 5 radii) the spread are taken
# around that.


def test_the_heaviest_window_by_weight_not_by_count() -> None:
    s = [120.0] * 12 + [170.0] * 4
    est = _est(s, [0.1 / 12] * 12 + [0.9 / 4] * 4, [1.0] * 12 + [2.0, 3.0, 2.5, 2.5])
    assert est == pytest.approx((170.0, 0.0, 0.9, 2.5), rel=1e-12, abs=1e-12)


def test_the_window_mean_is_refined_within_the_radius() -> None:
    # bins 9 and 10 (144 … 156 m) hold 150, 153, 156: mean 153; within 6 m of 153 lie all four
    est = _est([150.0, 153.0, 156.0, 159.0])
    assert est == pytest.approx((154.5, np.sqrt(11.25), 1.0, 1.0), rel=1e-12)


def test_the_heaviest_pair_of_bins_not_the_heaviest_bin() -> None:
    # bins 9 … 12 hold 0.2, 0.3, 0.35, 0.15: the pair (10, 11) = 0.65 wins, 150 … 162 m
    est = _est([150.0, 155.0, 160.0, 165.0], [0.2, 0.3, 0.35, 0.15])
    centre = (0.3 * 155.0 + 0.35 * 160.0) / 0.65
    spread = np.sqrt(
        sum(w * (x - centre) ** 2 for x, w in [(150, 0.2), (155, 0.3), (160, 0.35), (165, 0.15)])
    )
    assert est == pytest.approx((centre, spread, 0.65, 1.0), rel=1e-12)


def test_the_spread_is_taken_within_five_radii_of_the_estimate() -> None:
    # 183 lies exactly 30 m (5 radii) from the estimate 153, 185 beyond
    s = [150.0] * 8 + [156.0] * 4 + [180.0, 183.0, 185.0, 200.0]
    est = _est(s, [0.05] * 8 + [0.1] * 4 + [0.05] * 4)
    spread = np.sqrt((0.4 * 9 + 0.4 * 9 + 0.05 * 27**2 + 0.05 * 30**2) / 0.9)
    assert est == pytest.approx((153.0, spread, 0.8, 1.0), rel=1e-12)


def test_a_mass_of_half_or_more_reports_the_local_spread_below_the_global_one() -> None:
    assert _est([150.0] * 8 + [190.0] * 8) == (150.0, 0.0, 0.5, 1.0)
    s = [150.0] * 7 + [190.0] * 7 + [120.0] * 2
    est = _est(s)  # less than half: at least the global spread
    _mean, std = pf.weighted_mean_std(np.array(s), np.zeros(16))
    assert est[0] == 150.0 and est[1] == pytest.approx(std, rel=1e-12) and est[2] == 7 / 16


def test_the_speed_is_the_weighted_mean_within_the_radius() -> None:
    est = _est([150.0, 152.0, 154.0, 190.0], None, [1.0, 2.0, 4.0, 8.0])
    assert est == pytest.approx((152.0, np.sqrt(8.0 / 3.0), 0.75, 7.0 / 3.0), rel=1e-12)


def test_particles_beyond_the_margins_count_in_the_end_bins() -> None:
    # update is given predicted particles, which predict keeps within the margins; others
    # (a caller's own) fall in the first or last bin, not out of the estimate
    assert _est([80.0, 80.0, 80.0, 150.0]) == pytest.approx((80.0, 0.0, 0.75, 1.0))
    assert _est([150.0, 220.0, 220.0, 220.0]) == pytest.approx((220.0, 0.0, 0.75, 1.0))
    assert _est([85.0, 91.0, 150.0, 150.0, 150.0])[0] == pytest.approx(150.0)


def test_no_particle_within_the_radius_of_the_window_mean_gives_no_mass() -> None:
    # the bins are (120 m + 1e-9) / 20 wide, a hair over the 6 m radius: two particles two bin
    # widths apart (the first window's edges) are each just beyond the radius of their mean
    width = (210.0 + 1e-9 - 90.0) / 20
    s = [90.0, 90.0 + width * 2]
    centre, spread, mass, speed = _est(s, None, [3.0, 3.0])
    assert centre == pytest.approx(90.0 + width) and centre - 90.0 > RADIUS
    assert mass == 0.0 and speed == 0.0 and spread == pytest.approx(width)


def test_a_short_map_still_has_eight_bins() -> None:
    # a radius of 20 m: the 120 m of map and margins are 6 radii, but at least 8 bins (of 15 m)
    # are made, so 90 and 120 m share the first pair of bins (90 … 120 m)
    cfg = replace(CFG, converged_radius_kf=10.0)
    est = estimate_mode(np.array([[90.0, 1.0], [120.0, 1.0]]), np.zeros(2), MODEL, cfg)
    assert est == pytest.approx((105.0, 15.0, 1.0, 1.0), rel=1e-12)


@pytest.mark.parametrize(
    ("s", "w", "want"),
    [
        # bins from 90 m (the map's start less the margin): 95 m is in the first, 114 m in the
        # fifth; and 123 m (bins 5 … 6) and 150 m, 27 m apart
        ([95.0, 114.0], [2 / 3, 1 / 3], (95.0, np.sqrt(19.0**2 / 3), 2 / 3, 1.0)),
        ([123.0, 150.0], [2 / 3, 1 / 3], (123.0, np.sqrt(27.0**2 / 3), 2 / 3, 1.0)),
        # 90 m is in the first bin, 108 m in the third: the first pair (90 … 102 m) wins a tie
        ([90.0, 108.0], [0.5, 0.5], (90.0, 9.0 * np.sqrt(2.0), 0.5, 1.0)),
        # 162.3 m is in bin 12 (162 … 168 m) with 170.4 m in bin 13: one window of 6 m bins
        ([170.4, 162.3], [0.5, 0.5], (166.35, 4.05, 1.0, 1.0)),
        # the window 192 … 204 m (bins 17, 18) is not the last: 209.3 m (bin 19) is left out
        (
            [209.3, 200.3, 193.5],
            [1 / 3] * 3,
            (196.9, np.sqrt((12.4**2 + 2 * 3.4**2) / 3), 2 / 3, 1),
        ),
        # 102 m lies exactly the radius (6 m) from the estimate 96 m: within it
        ([102.0, 93.0], [1 / 3, 2 / 3], (96.0, np.sqrt(18.0), 1.0, 1.0)),
        # 219 m, beyond the margin, counts in the last bin with 210 m
        ([219.0, 210.0], [2 / 3, 1 / 3], (216.0, np.sqrt(18.0), 1.0, 1.0)),
    ],
)
def test_the_bins_start_at_the_margin_and_are_one_radius_wide(
    s: list[float], w: list[float], want: tuple[float, float, float, float]
) -> None:
    assert _est(s, w) == pytest.approx(want, rel=1e-9)


def test_a_particle_on_the_windows_lower_edge_is_inside_it() -> None:
    width = (210.0 + 1e-9 - 90.0) / 20
    edge = 90.0 + width * 10  # the lower edge of bin 10, and of the window (bins 10, 11)
    est = _est([edge, edge + 9.0])
    assert est == pytest.approx((edge + 4.5, 4.5, 1.0, 1.0), rel=1e-12)
