"""The route filter's mechanics, one at a time: when it resamples, what resampling and the
motion model do to the particles, and that an odometry speed drives the motion.

These pin the rules themselves (a flipped comparison or an ignored input fails here), where
tests/test_route_filter.py checks that the whole filter localizes.
"""

from dataclasses import replace

import numpy as np
import pytest

from vizloc import pf
from vizloc.route import filter as rf
from vizloc.route import hypotheses as hyp

M = 300
MODEL = rf.RouteModel(
    keyframe_s_m=np.arange(M, dtype=np.float64), nominal_speed_mps=1.0, keyframe_spacing_m=1.0
)
N = 400
# no injection: the particles after an update are the resampled (or kept) ones only
NO_INJECT = rf.RouteFilterConfig(
    n_particles=N, inject_min_fraction=0.0, max_inject_fraction=0.0, resample_speed_jitter_log=0.0
)


def _state_with_ess(cfg: rf.RouteFilterConfig, sharpness: float, seed: int = 0) -> rf.FilterState:
    """A state whose weights fall off exponentially along the particles (larger sharpness:
    lower ESS)."""
    st = rf.init_state(MODEL, cfg, np.random.default_rng(seed))
    log_w = pf.log_normalize(-sharpness * np.linspace(0.0, 1.0, N))
    return replace(st, log_w=log_w)


FLAT_Z = np.zeros(M)  # the same score everywhere: the likelihood changes no weight


@pytest.mark.parametrize("threshold", [0.3, 0.5, 0.8])
def test_resampled_exactly_when_the_ess_is_below_the_threshold(threshold: float) -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=threshold)
    seen = {True: 0, False: 0}
    for sharpness in np.linspace(0.0, 8.0, 41):
        st = _state_with_ess(cfg, float(sharpness))
        ess = pf.effective_sample_size(st.log_w)
        new, upd = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, cfg, np.random.default_rng(1))
        assert upd.ess == pytest.approx(ess)
        assert upd.resampled == (ess < threshold * N), (sharpness, ess / N, threshold)
        seen[upd.resampled] += 1
        if upd.resampled:
            # every particle is a copy of an old one, weights are uniform again
            assert np.allclose(new.log_w, -np.log(N))
            old = {tuple(p) for p in st.particles}
            assert all(tuple(p) in old for p in new.particles)
            assert len({tuple(p) for p in new.particles}) < N  # heavy ones copied, light gone
        else:
            np.testing.assert_array_equal(new.particles, st.particles)
            np.testing.assert_allclose(new.log_w, st.log_w, atol=1e-12)
    assert seen[True] >= 5 and seen[False] >= 5  # both sides of the threshold were tried


def test_resampling_copies_heavy_particles_in_proportion_to_their_weight() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0)  # always resample
    st = rf.init_state(MODEL, cfg, np.random.default_rng(0))
    w = np.full(N, 1e-9)
    w[:4] = [0.4, 0.3, 0.2, 0.1]
    st = replace(st, log_w=pf.log_normalize(np.log(w)))
    new, upd = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, cfg, np.random.default_rng(2))
    assert upd.resampled
    counts = [int(np.all(new.particles == st.particles[i], axis=1).sum()) for i in range(4)]
    assert counts == [160, 120, 80, 40]  # systematic: floor or ceil of N·w, here exact


def test_the_speed_jitter_at_resampling_moves_only_second_copies() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0, resample_speed_jitter_log=0.05)
    st = rf.init_state(MODEL, cfg, np.random.default_rng(0))
    w = np.full(N, 1e-12)
    w[7] = 1.0  # one particle carries the whole weight: N copies of it
    st = replace(st, log_w=pf.log_normalize(np.log(w)))
    new, _ = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, cfg, np.random.default_rng(3))
    assert np.all(new.particles[:, 0] == st.particles[7, 0])  # positions are copied
    v = new.particles[:, 1]
    assert int(np.sum(v == st.particles[7, 1])) == 1  # the first copy keeps its speed
    rel = np.log(v / st.particles[7, 1])
    assert 0.04 < float(np.std(rel)) < 0.06  # the others: log-normal jitter of σ 0.05


def _moving_state(speed_mps: float, seed: int = 0) -> rf.FilterState:
    st = rf.init_state(MODEL, NO_INJECT, np.random.default_rng(seed))
    sign = np.where(np.arange(N) % 2 == 0, 1.0, -1.0)
    particles = np.stack([np.full(N, 150.0), sign * speed_mps], axis=1)
    return replace(st, particles=particles, t_s=0.0)


def test_an_odometry_speed_sets_every_particles_speed_keeping_its_direction() -> None:
    st = _moving_state(0.5)
    out = rf.predict(st, 2.0, MODEL, NO_INJECT, np.random.default_rng(4), odometry_speed_mps=2.5)
    v = out[:, 1]
    assert np.all(np.sign(v) == np.sign(st.particles[:, 1]))  # each keeps its direction
    sigma = NO_INJECT.odometry_noise_rel * MODEL.nominal_speed_mps
    assert np.mean(np.abs(v)) == pytest.approx(2.5, abs=3 * sigma / np.sqrt(N))
    assert np.std(np.abs(v)) == pytest.approx(sigma, rel=0.15)
    # and the position moves by that speed over dt (plus the position noise)
    ds = out[:, 0] - st.particles[:, 0]
    assert np.mean(np.abs(ds)) == pytest.approx(5.0, rel=0.05)
    # a negative odometry speed is a magnitude: the particle's own sign gives the direction
    back = rf.predict(st, 2.0, MODEL, NO_INJECT, np.random.default_rng(4), odometry_speed_mps=-2.5)
    np.testing.assert_array_equal(back, out)


def test_without_odometry_the_speed_follows_a_small_random_walk() -> None:
    st = _moving_state(0.5)
    out = rf.predict(st, 2.0, MODEL, NO_INJECT, np.random.default_rng(4))
    v = out[:, 1]
    assert np.mean(np.abs(v)) == pytest.approx(0.5, abs=0.05)  # it keeps its own speed
    ds = out[:, 0] - st.particles[:, 0]
    assert np.mean(np.abs(ds)) == pytest.approx(1.0, rel=0.3)


def _peaked(at: int) -> np.ndarray:
    z = np.zeros(M)
    z[at] = 6.0
    return z


def test_a_frame_that_matches_many_places_brings_fewer_new_hypotheses() -> None:
    """The likelihood fell (w_fast ≪ w_slow): a distinctive frame injects the maximum share, a
    featureless one (every key frame as good as the best: ω = √(60 / 300)) that share × ω."""
    cfg = rf.RouteFilterConfig(n_particles=N)
    st = replace(rf.init_state(MODEL, cfg, np.random.default_rng(0)), w_slow=1.0, w_fast=1e-3)

    def injected(z_now: np.ndarray) -> int:
        _, upd = rf.update(st, st.particles, z_now, 3.0, MODEL, cfg, np.random.default_rng(1))
        return upd.injected

    assert injected(_peaked(103)) == int(cfg.max_inject_fraction * N)
    assert injected(np.ones(M)) == int(cfg.max_inject_fraction * np.sqrt(0.2) * N)


def _localized_at(places: list[float], weights: list[float]) -> rf.FilterState:
    """A localized state whose particles stand at ``places`` with those weights."""
    st = rf.init_state(MODEL, NO_INJECT, np.random.default_rng(0))
    reps = N // len(places)
    s = np.repeat(np.asarray(places, dtype=np.float64), reps)
    w = np.repeat(np.asarray(weights, dtype=np.float64) / reps, reps)
    particles = np.stack([s, np.ones(s.size)], axis=1)
    log_w = pf.log_normalize(np.log(w))
    return replace(st, particles=particles, log_w=log_w, converged=True, localization="localized")


def test_once_localized_the_key_frames_under_the_weight_and_a_random_sample_are_scored() -> None:
    cfg = replace(NO_INJECT, subset_margin_kf=2.5, subset_random=10)  # windows of ±3 key frames
    # clusters near the start, in the middle (between two key frames), past the end, and one
    # holding less than 1 % of the weight, which gets no window of its own
    st = _localized_at([1.0, 100.4, 250.0, 305.0], [0.3, 0.4, 0.005, 0.295])
    subset, random_part = rf.keyframes_to_score(st, MODEL, cfg, np.random.default_rng(5))
    assert subset is not None and random_part is not None
    windows = set(range(0, 5)) | set(range(98, 105)) | set(range(296, 300))
    assert windows <= set(subset.tolist())
    assert set(subset.tolist()) == windows | set(random_part.tolist())
    assert random_part.size == 10 and np.all((random_part >= 0) & (random_part < M))
    np.testing.assert_array_equal(subset, np.unique(subset))  # sorted, each once
    not_yet = replace(st, converged=False)  # before a fix every key frame is scored
    assert rf.keyframes_to_score(not_yet, MODEL, cfg, np.random.default_rng(5)) == (None, None)


@pytest.mark.parametrize("seed", range(5))
def test_the_random_key_frames_are_distinct(seed: int) -> None:
    cfg = replace(NO_INJECT, subset_margin_kf=1.0, subset_random=64)
    st = _localized_at([150.0], [1.0])
    _, random_part = rf.keyframes_to_score(st, MODEL, cfg, np.random.default_rng(seed))
    assert random_part is not None and np.unique(random_part).size == 64


@pytest.mark.parametrize(("n_random", "scored_all"), [(10, False), (11, True)])
def test_a_subset_of_half_the_map_or_more_scores_every_key_frame(
    n_random: int, scored_all: bool
) -> None:
    # one window of 2·69 + 1 = 139 key frames; with 11 random ones that is M // 2 = 150
    cfg = replace(NO_INJECT, subset_margin_kf=69.0, subset_random=n_random)
    st = _localized_at([150.0], [1.0])
    subset, _ = rf.keyframes_to_score(st, MODEL, cfg, np.random.default_rng(0))
    assert (subset is None) == scored_all


def test_a_speed_is_proposed_only_when_a_third_frame_confirms_it() -> None:
    cfg = replace(NO_INJECT, top_inject=2, speed_history=3)
    # best matches of the last frames (t, s of the best two): a vehicle at 2 m/s through
    # 10 (t=1) and 12 (t=2), and chance matches elsewhere
    recent_top = np.array([[1.0, 10.0, 250.0], [2.0, 12.0, 40.0], [3.0, 14.0, 90.0]])
    s, v, _ = hyp.speed_candidates(np.array([16.0, 200.0]), 4.0, recent_top, MODEL, cfg)
    assert list(zip(s.tolist(), v.tolist(), strict=True)).count((16.0, 2.0)) >= 1
    assert 200.0 not in s.tolist()  # nothing earlier lines up with it
    # a frame of the same time or later, or an unknown one, is not a past frame
    later = recent_top.copy()
    later[:2, 0] = [4.0, np.nan]
    assert hyp.speed_candidates(np.array([16.0]), 4.0, later, MODEL, cfg)[0].size == 0


def test_the_initial_state_is_uniform_both_ways_with_no_likelihood_seen_yet() -> None:
    st = rf.init_state(MODEL, NO_INJECT, np.random.default_rng(0))
    backwards = float(np.mean(st.particles[:, 1] < 0))
    assert 0.4 < backwards < 0.6  # reverse_fraction 0.5: each particle draws its direction
    assert st.w_slow == 0.0 and st.w_fast == 0.0  # the AMCL averages start from the first frame
    assert st.kf_mean.shape == (M,) and not st.kf_mean.any()
    assert st.kf_count.dtype == np.int64 and st.kf_count.shape == (M,) and not st.kf_count.any()


@pytest.mark.parametrize("dt_s", [0.0, -1.0])
def test_no_time_or_a_step_back_in_time_moves_nothing(dt_s: float) -> None:
    st = _moving_state(0.5)
    out = rf.predict(st, dt_s, MODEL, NO_INJECT, np.random.default_rng(4))
    np.testing.assert_array_equal(out, st.particles)


def test_only_particles_beyond_the_margin_are_drawn_again() -> None:
    margin = NO_INJECT.outside_margin_kf * MODEL.keyframe_spacing_m
    st = _moving_state(0.5)
    s = np.tile([MODEL.start_m - margin / 2, MODEL.end_m - 1.0, MODEL.end_m + margin / 2], N)[:N]
    s[:10] = MODEL.end_m + 2 * margin  # these left the map and its margin
    st = replace(st, particles=np.stack([s, st.particles[:, 1]], axis=1))
    out = rf.predict(st, 0.0, MODEL, NO_INJECT, np.random.default_rng(4))
    np.testing.assert_array_equal(out[10:], st.particles[10:])
    assert np.all((out[:10, 0] >= MODEL.start_m) & (out[:10, 0] <= MODEL.end_m))
    assert np.all(np.isfinite(out[:10, 1])) and np.unique(out[:10, 0]).size == 10


def test_a_speed_jump_is_drawn_for_each_particle() -> None:
    cfg = replace(NO_INJECT, speed_noise_log=0.0, speed_noise_rel=0.0, speed_jump_rate=1e6)
    st = _moving_state(0.5)
    v = rf.predict(st, 1.0, MODEL, cfg, np.random.default_rng(4))[:, 1]
    jumps = np.abs(v) - 0.5
    assert np.unique(np.round(jumps, 12)).size > N // 2  # every particle jumped its own way


def _recent(speed: float, z_last: float = 5.0) -> np.ndarray:
    t = np.arange(5.0)
    return np.stack([t, 10.0 + speed * t, np.r_[np.full(4, 5.0), z_last]], axis=1)


def test_localized_when_the_estimates_move_like_one_vehicle_and_fit_now() -> None:
    loc = rf._localization
    assert loc("searching", 0.9, False, _recent(2.0), 2.0, MODEL, NO_INJECT) == ("localized", 5.0)
    # the same track against the opposite speed: the estimates do not move like that
    assert loc("searching", 0.9, False, _recent(2.0), -2.0, MODEL, NO_INJECT)[0] == "searching"
    # a frame that does not fit now: searching before the first fix, lost after one
    poor = _recent(2.0, z_last=0.0)
    assert loc("searching", 0.9, False, poor, 2.0, MODEL, NO_INJECT)[0] == "searching"
    assert loc("localized", 0.9, False, poor, 2.0, MODEL, NO_INJECT)[0] == "lost"
    assert loc("lost", 0.3, False, _recent(2.0), 2.0, MODEL, NO_INJECT)[0] == "lost"
    assert loc("localized", 0.9, True, _recent(2.0), 2.0, MODEL, NO_INJECT)[0] == "lost"


def test_the_likelihood_averages_follow_amcl_and_set_the_injected_count() -> None:
    cfg = replace(NO_INJECT, inject_min_fraction=0.0, max_inject_fraction=0.5)
    st = replace(_localized_at([150.0], [1.0]), w_slow=0.8, w_fast=0.4)
    new, upd = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, cfg, np.random.default_rng(1))
    w = upd.mean_likelihood
    assert new.w_slow == pytest.approx(0.8 + cfg.alpha_slow * (w - 0.8))
    assert new.w_fast == pytest.approx(0.4 + cfg.alpha_fast * (w - 0.4))
    frac = float(np.clip(1.0 - new.w_fast / new.w_slow, 0.0, 0.5))
    # the injected share is scaled by the frame's evidence weight ω (upd.weight)
    assert 0 < frac < 0.5 and upd.injected == int(np.floor(frac * upd.weight * N))
    first, _ = rf.update(
        replace(st, w_slow=0.0, w_fast=0.0),
        st.particles,
        FLAT_Z,
        1.0,
        MODEL,
        cfg,
        np.random.default_rng(1),
    )
    assert first.w_slow == first.w_fast == pytest.approx(w)  # the first frame sets both


def test_injected_particles_take_the_mean_weight() -> None:
    cfg = replace(NO_INJECT, resample_ess_fraction=1.0, inject_min_fraction=0.1)
    cfg = replace(cfg, max_inject_fraction=0.1)
    st = _localized_at([150.0], [1.0])
    new, upd = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, cfg, np.random.default_rng(1))
    n_new = int(np.floor(0.1 * upd.weight * N))  # the share, scaled by the frame's weight ω
    assert n_new > 0 and upd.injected == n_new and upd.resampled
    assert int(np.sum(new.particles[:, 0] != 150.0)) >= n_new - 2  # new places
    np.testing.assert_allclose(new.log_w, -np.log(N))  # resampled, then injected at 1/N
    assert upd.converged is False and new.converged is False
    assert upd.speed_mps == pytest.approx(1.0)  # the particles' speed at the estimate


def test_after_a_fix_new_hypotheses_elsewhere_drive_at_the_modes_speed() -> None:
    """A frame that matches only 100 key frames away (a kidnap): the hypotheses injected there
    keep the speed the localized mode had (1 m/s); before a first fix they take the prior's
    (either direction, 0.3–4×)."""
    cfg = replace(NO_INJECT, inject_min_fraction=0.5, max_inject_fraction=0.5)
    fixed = _localized_at([150.0], [1.0])
    searching = replace(fixed, localization="searching", converged=False)
    speeds = {}
    for name, st in (("fixed", fixed), ("searching", searching)):
        new, upd = rf.update(
            st, st.particles, _peaked(250), 1.0, MODEL, cfg, np.random.default_rng(3)
        )
        there = np.abs(new.particles[:, 0] - 250.0) <= 1.0
        assert upd.injected > 0 and np.count_nonzero(there) >= 30
        speeds[name] = new.particles[there, 1]
    rel = np.log(speeds["fixed"])  # all forwards, about 1 m/s
    assert np.all(speeds["fixed"] > 0) and abs(float(np.median(rel))) < 0.05
    assert float(np.std(rel)) == pytest.approx(0.2, abs=0.05)
    assert np.mean(speeds["searching"] < 0) > 0.3  # the prior: both ways


def test_a_spread_out_posterior_reports_at_least_its_global_spread() -> None:
    st = _localized_at([100.0, 200.0, 250.0], [0.4, 0.3, 0.3])
    _, upd = rf.update(st, st.particles, FLAT_Z, 1.0, MODEL, NO_INJECT, np.random.default_rng(1))
    assert upd.estimate_s_m == pytest.approx(100.0) and upd.mass == pytest.approx(0.4)
    _mean, std = pf.weighted_mean_std(st.particles[:, 0], st.log_w)
    assert upd.spread_m >= std > 50
