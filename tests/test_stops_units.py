"""The parts of vizloc.route.stops: the descriptor change, where the map moves on, and the hold
(the real Gardens Point stops are in test_stops.py)."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from vizloc import pf
from vizloc.route import filter as rf
from vizloc.route import stops
from vizloc.route.estimate import estimate_mode
from vizloc.route.scoring import make_scorer


def test_keyframe_changes_are_one_minus_the_ncc_of_neighbours_across_chunks(monkeypatch):
    desc = np.random.default_rng(1).normal(size=(11, 1, 40)).astype(np.float32)
    desc[5] = desc[4] * 3 + 1  # the same picture: no change
    monkeypatch.setattr(stops, "_CHUNK_ROWS", 4)
    got = stops.keyframe_changes(desc)
    units = [stops.unit(d) for d in desc]
    want = [1.0 - float(a @ b) for a, b in itertools.pairwise(units)]
    np.testing.assert_allclose(got, [*want, want[-1]], atol=1e-6)
    assert got[4] == pytest.approx(0.0, abs=1e-6)
    assert stops.keyframe_changes(desc[:1]).tolist() == [0.0]
    two = stops.keyframe_changes(desc[:2])
    np.testing.assert_allclose(two, [want[0], want[0]], atol=1e-6)


def test_keyframe_changes_of_flat_and_faint_descriptors():
    rng = np.random.default_rng(2)
    desc = rng.normal(size=(4, 1, 30)) * 1e-3  # faint: a norm far below 1
    desc[2] = 5.0  # flat: no pattern, so it correlates with nothing
    got = stops.keyframe_changes(desc)
    units = [stops.unit(d) for d in desc]
    assert got[0] == pytest.approx(1.0 - float(units[0] @ units[1]), abs=1e-6)
    assert got[1] == got[2] == 1.0
    assert np.isfinite(got).all()


def test_the_changes_are_computed_in_double_precision():
    """float32 sums over a real descriptor's 5,248 values would be off by ~1e-7."""
    desc = np.random.default_rng(6).random((3, 1, 5248)).astype(np.float32)
    ref = desc.reshape(3, -1).astype(np.float64)
    ref -= ref.mean(axis=1, keepdims=True)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    want = 1.0 - np.einsum("ij,ij->i", ref[:-1], ref[1:])
    np.testing.assert_allclose(stops.keyframe_changes(desc)[:2], want, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(stops.unit(desc[0]), ref[0].astype(np.float32))


def test_unit_is_zero_mean_unit_norm_float32_and_zero_for_a_flat_descriptor():
    u = stops.unit(np.array([[0.0, 0.1, 0.2]]))  # a norm below 1 after centering
    assert u.dtype == np.float32
    np.testing.assert_allclose(u, [-(0.5**0.5), 0.0, 0.5**0.5], atol=1e-7)
    flat = stops.unit(np.full(5, 3.0))
    assert flat.dtype == np.float32 and flat.tolist() == [0.0] * 5


def test_only_the_default_scorer_tells_stops():
    assert [stops.tells_stops(make_scorer(n)) for n in ("combined", "patch-sad", "edge-ncc")] == [
        True,
        False,
        False,
    ]


def test_a_query_s_descriptor_is_its_scoring_query_s():
    scorer = make_scorer("combined")
    desc = scorer.describe(np.random.default_rng(3).integers(0, 255, (64, 96, 3), dtype=np.uint8))
    assert stops.descriptor_of(scorer.prepare(desc)) is not None
    np.testing.assert_array_equal(stops.descriptor_of(scorer.prepare(desc)), desc)
    np.testing.assert_array_equal(stops.descriptor_of(desc), desc)


MODEL = rf.RouteModel(
    keyframe_s_m=np.arange(20.0),
    nominal_speed_mps=1.0,
    keyframe_spacing_m=1.0,
    keyframe_change=np.r_[np.full(10, 0.2), np.full(10, 0.001)],  # the map stood from 10 on
)
CFG = rf.RouteFilterConfig(n_particles=50)


def _state(estimate: float, localization: str = "localized") -> rf.FilterState:
    state = rf.init_state(MODEL, CFG, np.random.default_rng(0))
    recent = np.array([[t, estimate - 4 + t, 3.0] for t in range(5)], dtype=float)
    unit = stops.unit(np.arange(30.0))
    return replace(state, t_s=4.0, recent=recent, localization=localization, last_query=unit)


def test_a_repeated_frame_holds_only_where_the_map_moves_on():
    same, other = stops.unit(np.arange(30.0)), stops.unit(np.arange(30.0) ** 2)
    assert stops.standing(_state(5.0), same, MODEL, CFG)
    assert not stops.standing(_state(5.0), other, MODEL, CFG)  # it moved
    assert not stops.standing(_state(15.0), same, MODEL, CFG)  # where the map stood too
    assert stops.standing(_state(15.0, "searching"), same, MODEL, CFG)  # no fix: no place
    off = replace(CFG, stop_max_change=0.0)
    assert not stops.standing(_state(5.0), same, MODEL, off)
    assert not stops.standing(replace(_state(5.0), last_query=None), same, MODEL, CFG)


def _model(static: list[int], min_change: float = 0.2) -> rf.RouteModel:
    change = np.full(20, min_change)
    change[static] = 0.001
    return replace(MODEL, keyframe_change=change)


@pytest.mark.parametrize(
    ("static", "estimate", "holds"),
    [
        ([15], 13.0, True),  # the key frames around the estimate: j - 1 … j + 1
        ([15], 14.0, False),
        ([15], 16.0, False),
        ([15], 17.0, True),
        ([17], 25.0, True),  # beyond the end: the last key frame's window
        ([18], 25.0, False),
        ([2], -3.0, True),  # before the start: the first key frame's window
        ([0], -3.0, False),
        ([1], -3.0, False),
    ],
)
def test_the_map_moves_on_where_the_key_frames_around_the_estimate_change(static, estimate, holds):
    same = stops.unit(np.arange(30.0))
    assert stops.standing(_state(estimate), same, _model(static), CFG) is holds


def test_standing_at_the_thresholds_and_without_an_estimate():
    before = stops.unit(np.arange(30.0))
    now = stops.unit(np.arange(30.0) + np.random.default_rng(4).normal(0, 0.3, 30))
    change = 1.0 - float(before @ now)
    state = replace(_state(5.0), last_query=before)
    assert stops.standing(state, now, MODEL, replace(CFG, stop_max_change=change * 1.01))
    assert not stops.standing(state, now, MODEL, replace(CFG, stop_max_change=change))
    # a map change of exactly stop_map_min_change moves on
    assert stops.standing(
        _state(5.0), before, _model([], 0.25), replace(CFG, stop_map_min_change=0.25)
    )
    assert stops.standing(replace(_state(5.0), recent=None), before, MODEL, CFG)
    nan_recent = _state(5.0).recent.copy()
    nan_recent[-1, 1] = np.nan
    assert stops.standing(replace(_state(5.0), recent=nan_recent), before, MODEL, CFG)
    assert stops.standing(_state(15.0), before, replace(MODEL, keyframe_change=None), CFG)
    assert not stops.standing(_state(5.0), before[:-1], MODEL, CFG)  # another descriptor


def test_off_is_off_even_where_rounding_makes_a_repeat_change_below_zero():
    rng = np.random.default_rng(5)
    while True:  # a unit vector whose float32 product with itself rounds above 1
        u = stops.unit(rng.normal(size=64))
        if float(u @ u) > 1.0:
            break
    state = replace(_state(5.0), last_query=u)
    assert stops.standing(state, u, MODEL, CFG)
    assert not stops.standing(state, u, MODEL, replace(CFG, stop_max_change=0.0))


def test_the_hold_keeps_the_belief_and_stops_the_clock():
    state = _state(5.0)
    z = np.zeros(20)
    z[7] = 5.0
    state = replace(state, recent_top=np.array([[1.0, 3.0], [2.0, 4.0]]), converged=True)
    held, upd = stops.hold(state, 0.5, z, MODEL, CFG)
    assert held.particles is state.particles and held.log_w is state.log_w
    assert held.t_s == 4.5 and held.localization == "localized" and held.converged
    np.testing.assert_array_equal(held.recent[:, 0], state.recent[:, 0] + 0.5)
    np.testing.assert_array_equal(held.recent[:, 1:], state.recent[:, 1:])
    np.testing.assert_array_equal(held.recent_top, [[1.5, 3.0], [2.5, 4.0]])
    estimate, spread, mass, speed = estimate_mode(state.particles, state.log_w, MODEL, CFG)
    assert (upd.estimate_s_m, upd.spread_m, upd.mass, upd.speed_mps) == (
        estimate,
        spread,
        mass,
        speed,
    )
    assert upd.ess == pf.effective_sample_size(state.log_w)
    assert upd.log_w is state.log_w and upd.converged is True
    assert upd.resampled is False and upd.injected == 0 and upd.weight == 0.0
    assert np.isnan(upd.mean_likelihood) and upd.localization == "localized"
    assert upd.outside_map is False
    back, _ = stops.hold(state, -2.0, z, MODEL, CFG)  # time never runs backwards
    assert back.t_s == 4.0
    first, _ = stops.hold(replace(state, t_s=None), 1.0, z, MODEL, CFG)
    assert first.t_s is None
    # before the first fix, while the particles hold no mode of their own (on this map of 20
    # key frames, twice the 0.21 of the window a uniform prior fills), it reports this frame's
    # best match, as a step does
    _, searching = stops.hold(replace(state, localization="searching"), 1.0, z, MODEL, CFG)
    assert searching.estimate_s_m == 7.0 and searching.outside_map is False
    # without any score, the particles' estimate
    _, blind = stops.hold(
        replace(state, localization="searching"), 1.0, np.full(20, np.nan), MODEL, CFG
    )
    assert blind.estimate_s_m == estimate


@pytest.mark.parametrize(
    ("where", "outside"), [(19.0, False), (0.0, False), (21.5, True), (-2.0, True)]
)
def test_the_hold_says_when_the_estimate_is_beyond_an_end(where, outside):
    state = replace(_state(5.0), particles=np.array([[where, 1.0]]), log_w=np.zeros(1))
    _, upd = stops.hold(state, 1.0, np.zeros(20), MODEL, CFG)
    assert upd.estimate_s_m == where
    assert upd.outside_map is outside


def test_a_hold_after_the_vehicle_left_the_map_keeps_it_beyond_that_end():
    beyond = replace(
        _state(5.0, "lost"), particles=np.array([[20.5, 1.0]]), log_w=np.zeros(1), left_map=1
    )
    held, upd = stops.hold(beyond, 1.0, np.zeros(20), MODEL, CFG)
    assert held.left_map == 1 and upd.outside_map and upd.estimate_s_m == 20.5
    # a mode on the map is a hypothesis of its own: reported there, not beyond the end
    _, upd = stops.hold(
        replace(beyond, particles=np.array([[8.0, 1.0]])), 1.0, np.zeros(20), MODEL, CFG
    )
    assert not upd.outside_map and upd.estimate_s_m == 8.0
