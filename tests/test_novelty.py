"""A frame that repeats most of the last one (RouteFilterConfig.novelty_change): its evidence is
counted by the share that is new, so a train creeping into a station off the map does not turn
one chance match of its picture into a fix; frames of a moving vehicle count in full. Before a
fix the share is also measured against the query's own pace (novelty_typical_rel), so a train
slowing into a station counts its slow frames by the share they are new to it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vizloc import pf
from vizloc.route import filter as rf
from vizloc.route import stops
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map

KF = 100.0 + 2.0 * np.arange(51)
MODEL = rf.RouteModel(keyframe_s_m=KF, nominal_speed_mps=1.5, keyframe_spacing_m=2.0)
CFG = rf.RouteFilterConfig(
    n_particles=16, inject_min_fraction=0.0, max_inject_fraction=0.0, search_lambda=0.0
)


def _pair(change: float) -> tuple[np.ndarray, np.ndarray]:
    """Two unit descriptors whose 1 − NCC is ``change``."""
    rng = np.random.default_rng(0)
    a = stops.unit(rng.normal(size=400))
    b = rng.normal(size=400)
    b = stops.unit(b - (b @ a) * a)  # orthogonal to a
    cos = 1.0 - change
    return a, (cos * a + np.sqrt(1.0 - cos * cos) * b).astype(np.float32)


def _state(last_query: np.ndarray | None) -> rf.FilterState:
    st = rf.init_state(MODEL, replace(CFG, n_particles=16), np.random.default_rng(0))
    p = np.stack([np.linspace(105.0, 195.0, 16), np.full(16, 1.5)], axis=1)
    return replace(st, particles=p, log_w=np.full(16, -np.log(16)), last_query=last_query)


@pytest.mark.parametrize(
    ("change", "novelty_change", "expected"),
    [
        (0.0075, 0.015, 0.5),  # a creeping train: half of the frame is new
        (0.003, 0.015, 0.2),
        (0.015, 0.015, 1.0),
        (0.3, 0.015, 1.0),  # the route's next metre: all new
        (0.01, 0.0, 1.0),  # off
    ],
)
def test_the_new_share_of_a_frame_is_its_change_over_novelty_change(
    change: float, novelty_change: float, expected: float
) -> None:
    before, now = _pair(change)
    assert stops.change_since_moved(_state(before), now) == pytest.approx(change, abs=1e-5)
    cfg = replace(CFG, novelty_change=novelty_change)
    assert stops.novelty(
        _state(before), stops.change_since_moved(_state(before), now), cfg
    ) == pytest.approx(expected, rel=1e-3)


def test_a_first_frame_or_a_scorer_without_stops_counts_in_full() -> None:
    _, now = _pair(0.001)
    for st, frame in ((_state(None), now), (_state(now), None)):  # nothing to compare with,
        # or no descriptor that tells a stop
        assert stops.novelty(st, stops.change_since_moved(st, frame), CFG) == 1.0


def test_the_update_scales_the_frame_weight_by_its_novelty() -> None:
    st = _state(None)
    z = np.zeros(51)
    z[30] = 6.0  # one distinct match: ω = 1 from the frame itself
    _, full = rf.update(st, st.particles, z, 1.0, MODEL, CFG, np.random.default_rng(0))
    _, half = rf.update(st, st.particles, z, 1.0, MODEL, CFG, np.random.default_rng(0), novelty=0.5)
    assert full.weight == 1.0 and half.weight == pytest.approx(0.5)
    ll = rf.log_likelihood(st.particles[:, 0], z, MODEL, CFG, 0.5)
    np.testing.assert_allclose(half.log_w, pf.log_normalize(st.log_w + ll), rtol=0, atol=1e-12)
    _, none = rf.update(st, st.particles, z, 1.0, MODEL, CFG, np.random.default_rng(0), novelty=0)
    assert none.weight == CFG.observation_weight_min  # never below ω's floor


def test_a_bad_novelty_change_is_an_error_naming_it() -> None:
    from vizloc.errors import ConfigError

    with pytest.raises(ConfigError, match="novelty_change"):
        replace(CFG, novelty_change=-0.1).validate()


def _linked(files: list[Path], folder: Path) -> Path:
    folder.mkdir()
    for i, src in enumerate(files):
        (folder / f"{i:06d}{src.suffix.lower()}").symlink_to(src.resolve())
    return folder


@pytest.fixture(scope="module")
def nordland_stop(data_root: Path, tmp_path_factory):
    """A winter map of Nordland's frames 1800–3575, and summer frames 200–399: a stretch the
    map does not hold, with two stops (frames ~250–264 and ~345–364 differ by 0.006–0.01)."""
    root = data_root / "nordland_trimmed"
    work = tmp_path_factory.mktemp("novelty")
    winter = sorted((root / "winter").iterdir())
    summer = sorted((root / "summer").iterdir())
    kmap = build_map(
        _linked(winter[1800:], work / "winter"),
        work / "map",
        MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0),
    )
    return kmap, _linked(summer[200:400], work / "summer")


def _localized_share(kmap, query: Path, cfg: LocalizeConfig, seed: int) -> float:
    steps = list(localize(make_context(kmap, cfg), query, seed=seed))
    return float(np.mean([s.localization == "localized" for s in steps]))


def test_a_train_standing_off_the_map_is_not_localized(nordland_stop) -> None:
    kmap, query = nordland_stop
    shares = [_localized_share(kmap, query, LocalizeConfig(), seed) for seed in range(6)]
    off = LocalizeConfig(filter=replace(rf.RouteFilterConfig(), novelty_change=0.0))
    before = [_localized_share(kmap, query, off, seed) for seed in (2, 3)]
    print(f"localized: {shares}; without the novelty factor, seeds 2 and 3: {before}")
    # measured: 0 on seeds 0–5; without the factor 0.02 and 0.06 (false fixes at the stops)
    assert max(shares) <= 0.01
    assert max(before) > 0.01


@pytest.fixture(scope="module")
def slowing_train(data_root: Path, tmp_path_factory):
    """The Gardens Point night map, and Nordland summer frames 3000–3575, every 4th: a train
    slowing into a station (query steps ~60–75 differ from the one before by 0.025–0.04, its
    other steps by ~0.3), a place the map does not hold."""
    work = tmp_path_factory.mktemp("slowing")
    kmap = build_map(
        data_root / "gardens_point_walking" / "night_right",
        work / "map",
        MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0),
    )
    summer = sorted((data_root / "nordland_trimmed" / "summer").iterdir())
    return kmap, _linked(summer[3000:3576:4], work / "summer")


def test_a_train_slowing_off_the_map_is_not_localized(slowing_train) -> None:
    kmap, query = slowing_train
    shares = [_localized_share(kmap, query, LocalizeConfig(), seed) for seed in range(3)]
    absolute = LocalizeConfig(filter=replace(rf.RouteFilterConfig(), novelty_typical_rel=0.0))
    before = _localized_share(kmap, query, absolute, 0)
    print(f"localized: {shares}; with the absolute scale only, seed 0: {before}")
    # measured: 0 on seeds 0–2; with novelty_change alone 0.104 (steps 65–79 on one key frame)
    assert max(shares) <= 0.01
    assert before > 0.01


def _with_history(changes: list[float], localization: str = "searching") -> rf.FilterState:
    history = np.full(32, np.nan)
    if changes:
        history[-len(changes) :] = changes
    return replace(_state(None), recent_changes=history, localization=localization)


RELATIVE = CFG  # the default novelty_typical_rel, 0.25
ABSOLUTE = replace(CFG, novelty_typical_rel=0.0)


@pytest.mark.parametrize(
    ("history", "localization", "expected"),
    [
        ([0.3] * 32, "searching", 0.4),  # a tenth of the query's typical change: 0.03 / 0.075
        ([0.3] * 32, "lost", 1.0),  # after a fix: only the absolute scale, a mode coasts on
        ([0.3] * 32, "localized", 1.0),
        ([0.3] * 7, "searching", 1.0),  # too few frames to say what is typical
        ([0.1] * 32, "searching", 1.0),  # a slow query's slow frame is all new to it
    ],
)
def test_a_frame_changing_far_less_than_the_query_usually_does_counts_less_before_a_fix(
    history: list[float], localization: str, expected: float
) -> None:
    before, now = _pair(0.03)  # a frame 0.03 from the last one the filter moved on
    st = replace(_with_history(history, localization), last_query=before)
    assert stops.change_since_moved(st, now) == pytest.approx(0.03, abs=1e-5)
    assert stops.novelty(st, stops.change_since_moved(st, now), RELATIVE) == pytest.approx(
        expected, rel=1e-3
    )
    assert (
        stops.novelty(st, stops.change_since_moved(st, now), ABSOLUTE) == 1.0
    )  # 0.03 ≥ novelty_change


def test_the_changes_the_filter_moved_on_are_kept_for_novelty_history_frames() -> None:
    st = _state(None)
    _, now = _pair(0.2)
    for k in range(40):
        st = stops.moved_on(st, now, 0.01 * k, RELATIVE)
    assert st.recent_changes is not None and st.recent_changes.shape == (32,)
    np.testing.assert_allclose(st.recent_changes, 0.01 * np.arange(8, 40))
    assert st.last_query is now
    off = stops.moved_on(_state(None), now, 0.2, ABSOLUTE)
    assert off.recent_changes is None and off.last_query is now  # nothing kept when off
    with pytest.raises(Exception, match="novelty_typical_rel"):
        replace(CFG, novelty_typical_rel=1.5).validate()


def test_a_run_stored_before_the_newer_settings_resumes_without_them() -> None:
    from dataclasses import asdict

    from vizloc.route.run import config_from_meta

    stored = asdict(LocalizeConfig())
    assert config_from_meta(stored).filter == LocalizeConfig().filter
    added = ("novelty_change", "novelty_typical_rel", "relocalize_now_min_z")
    for name in added:
        del stored["filter"][name]  # a store written before the setting existed
    back = config_from_meta(stored).filter
    assert all(getattr(back, name) == 0.0 for name in added)
