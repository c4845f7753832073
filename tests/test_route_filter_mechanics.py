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
