"""Run engine and map builder on a generated drive: determinism, immutability, atomic maps."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.route.engine import LocalizeConfig, Step, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map, load_map
from vizloc.route.truth import IndexTruth


def test_map_has_a_key_frame_every_spacing_with_thumbnails_and_descriptors(route_map):
    assert route_map.size == 120
    np.testing.assert_allclose(np.diff(route_map.s_m), 2.0)
    assert route_map.length_m == pytest.approx(238.0)
    assert route_map.thumbnail_path(0).is_file() and route_map.thumbnail_path(119).is_file()
    assert route_map.descriptors("patch-sad").shape[0] == 120
    assert route_map.descriptors("edge-ncc").shape[0] == 120
    again = load_map(route_map.path)
    np.testing.assert_array_equal(again.s_m, route_map.s_m)


def test_keyframe_spacing_thins_the_map(route_folders, tmp_path):
    ref, _ = route_folders
    kmap = build_map(ref, tmp_path / "m", MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=5.0))
    assert kmap.size == 24
    np.testing.assert_allclose(np.diff(kmap.s_m), 5.0)


def test_untextured_frames_are_skipped_and_counted(route_folders, tmp_path):
    import cv2

    ref, _ = route_folders
    folder = tmp_path / "with_dark"
    folder.mkdir()
    for i, p in enumerate(sorted(ref.glob("*.png"), key=lambda p: int(p.stem[5:]))[:20]):
        img = cv2.imread(str(p))
        if 5 <= i < 9:
            img = np.full_like(img, 3)  # a tunnel: black frames
        cv2.imwrite(str(folder / f"f{i:03d}.png"), img)
    kmap = build_map(folder, tmp_path / "m", MapBuildConfig(spacing_m=1.0))
    assert kmap.meta["skipped_texture"] == 4
    assert kmap.size == 16
    assert not set(kmap.frame_index.tolist()) & {5, 6, 7, 8}


def test_the_map_keeps_each_key_frames_texture_and_the_filter_sees_it_relative(
    route_folders, tmp_path
):
    import cv2

    from vizloc.route.preprocess import texture_score

    ref, _ = route_folders
    files = sorted(ref.glob("*.png"), key=lambda p: int(p.stem[5:]))[:20]
    kmap = build_map(ref, tmp_path / "m", MapBuildConfig(spacing_m=1.0, stop=20))
    want = [texture_score(cv2.imread(str(files[i]))) for i in kmap.frame_index]
    np.testing.assert_allclose(kmap.texture, want, rtol=1e-12)
    np.testing.assert_allclose(load_map(kmap.path).texture, want, rtol=1e-12)
    model = make_context(kmap, LocalizeConfig()).model
    np.testing.assert_allclose(model.keyframe_texture_rel, np.asarray(want) / np.median(want))
    # a map built before the texture was kept: loaded without it, the filter does not scale ω
    kf = dict(np.load(kmap.path / "keyframes.npz"))
    del kf["texture"]
    np.savez(kmap.path / "keyframes.npz", **kf)
    old = load_map(kmap.path)
    assert old.texture is None
    assert make_context(old, LocalizeConfig()).model.keyframe_texture_rel is None


def test_cancelled_or_failed_build_leaves_no_map_folder(route_folders, tmp_path):
    ref, _ = route_folders
    calls = []

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 10

    with pytest.raises(KeyboardInterrupt):
        build_map(ref, tmp_path / "m", MapBuildConfig(spacing_m=1.0), should_stop=stop)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="nope"):
        build_map(tmp_path / "nope", tmp_path / "m2")
    assert list(tmp_path.iterdir()) == []


def test_bad_map_parameters_name_the_field(route_folders, tmp_path):
    ref, _ = route_folders
    with pytest.raises(ConfigError, match="keyframe_spacing_m"):
        build_map(ref, tmp_path / "m", MapBuildConfig(keyframe_spacing_m=0.0))
    with pytest.raises(ConfigError, match="scorers"):
        build_map(ref, tmp_path / "m", MapBuildConfig(scorers=("sift",)))
    (tmp_path / "exists").mkdir()
    with pytest.raises(VizlocError, match="already exists"):
        build_map(ref, tmp_path / "exists")


def _run(route_map, query: Path, seed: int) -> list[Step]:
    ctx = make_context(route_map, LocalizeConfig(), IndexTruth(route_map, tolerance=2.0))
    return list(localize(ctx, query, seed=seed))


def test_same_seed_gives_identical_steps_and_another_seed_differs(route_map, route_folders):
    _, query = route_folders
    a = _run(route_map, query, 7)
    b = _run(route_map, query, 7)
    c = _run(route_map, query, 8)
    assert len(a) == 120
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa.particles, sb.particles)
        np.testing.assert_array_equal(sa.log_weights, sb.log_weights)
        assert sa.estimate_s_m == sb.estimate_s_m
    assert any(not np.array_equal(x.particles, y.particles) for x, y in zip(a, c, strict=True))


def test_filter_localizes_the_degraded_traversal(route_map, route_folders):
    _, query = route_folders
    steps = _run(route_map, query, 0)
    conv = next(s.step for s in steps if s.converged)
    assert conv <= 15
    err = np.array([s.error for s in steps[conv:]])
    assert np.mean(err <= 2.0) >= 0.95


def test_once_converged_only_the_keyframes_under_the_particles_are_scored(route_map, route_folders):
    from dataclasses import replace

    from vizloc.route.filter import RouteFilterConfig

    _, query = route_folders
    fcfg = replace(RouteFilterConfig(), subset_random=8, subset_margin_kf=3.0)
    ctx = make_context(route_map, LocalizeConfig(filter=fcfg), IndexTruth(route_map))
    steps = list(localize(ctx, query, seed=0))
    conv = next(s.step for s in steps if s.converged)
    later = [len(s.scored_idx) for s in steps[conv + 3 :]]
    assert np.median(later) < route_map.size / 2
    assert np.mean([s.error <= 2.0 for s in steps[conv:]]) >= 0.9


def test_once_converged_the_key_frames_under_the_particles_do_not_learn_their_own_match(
    route_map, route_folders
):
    """A key frame's running mean is its score against other places: once localized only the
    map's random sample updates it, so the key frame the query is at keeps its contrast (and
    has it again when the query comes back)."""
    from dataclasses import replace

    from vizloc.io.sources import open_source
    from vizloc.route.engine import initial_checkpoint, localize_steps
    from vizloc.route.filter import RouteFilterConfig

    _, query = route_folders
    fcfg = replace(RouteFilterConfig(), subset_random=8, subset_margin_kf=3.0)
    ctx = make_context(route_map, LocalizeConfig(filter=fcfg), IndexTruth(route_map))
    with open_source(query) as src:
        pairs = list(localize_steps(ctx, src, initial_checkpoint(ctx, 0)))
    learned = []  # per localized step that scored a subset: did the key frame it is at learn?
    for (_, before), (step, after) in itertools.pairwise(pairs):
        if step.converged and step.scored_idx.size < route_map.size:
            at = int(np.argmin(np.abs(route_map.s_m - step.estimate_s_m)))
            learned.append(after.state.kf_count[at] > before.state.kf_count[at])
    assert len(learned) >= 50
    # only when it was drawn into the random sample: 8 of 120 key frames a step
    assert np.mean(learned) <= 0.2


def test_a_yielded_step_is_read_only_and_not_changed_by_later_steps(route_map, route_folders):
    _, query = route_folders
    ctx = make_context(route_map, LocalizeConfig(), None)
    gen = localize(ctx, query, seed=0)
    first = next(gen)
    snapshot = (first.particles.copy(), first.log_weights.copy(), first.estimate_s_m)
    with pytest.raises(ValueError, match="read-only"):
        first.particles[0, 0] = 1.0
    with pytest.raises(AttributeError):
        first.estimate_s_m = 3.0  # type: ignore[misc]
    for _ in range(20):
        next(gen)
    np.testing.assert_array_equal(first.particles, snapshot[0])
    np.testing.assert_array_equal(first.log_weights, snapshot[1])
    assert first.estimate_s_m == snapshot[2]
    assert first.error is None and first.truth_s_m is None


def test_step_round_trips_through_a_record(route_map, route_folders):
    _, query = route_folders
    ctx = make_context(route_map, LocalizeConfig(), IndexTruth(route_map))
    step = next(localize(ctx, query, seed=0))
    again = Step.from_record(step.to_record())
    np.testing.assert_array_equal(again.particles, step.particles)
    assert again.truth_frame == step.truth_frame == 0.0
