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


def _localized_at(places: list[float], weights: list[float]) -> rf.FilterState:
    """A localized state whose particles stand at ``places`` with those weights."""
    st = rf.init_state(MODEL, NO_INJECT, np.random.default_rng(0))
    reps = N // len(places)
    s = np.repeat(np.asarray(places, dtype=np.float64), reps)
    w = np.repeat(np.asarray(weights, dtype=np.float64) / reps, reps)
    particles = np.stack([s, np.ones(s.size)], axis=1)
    return replace(st, particles=particles, log_w=pf.log_normalize(np.log(w)), converged=True)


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
    s, v = rf._speed_candidates(np.array([16.0, 200.0]), 4.0, recent_top, MODEL, cfg)
    assert list(zip(s.tolist(), v.tolist(), strict=True)).count((16.0, 2.0)) >= 1
    assert 200.0 not in s.tolist()  # nothing earlier lines up with it
    # a frame of the same time or later, or an unknown one, is not a past frame
    later = recent_top.copy()
    later[:2, 0] = [4.0, np.nan]
    assert rf._speed_candidates(np.array([16.0]), 4.0, later, MODEL, cfg)[0].size == 0
