"""A vehicle standing still (vizloc.route.stops): a real Gardens Point drive that stops for
30 frames, as repeated images and as an H.264 video with sensor noise, stays localized through
the stop and after it (the parts: test_stops_units.py)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.io.videoio import write_video
from vizloc.route import filter as rf
from vizloc.route import stops
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.scoring import make_scorer

STOP_AT, STOP_FRAMES = 100, 30
# the query's frames: the drive, standing at frame 100 for 30 more frames
ORDER = np.r_[0 : STOP_AT + 1, np.full(STOP_FRAMES, STOP_AT), STOP_AT + 1 : 200]
HELD = slice(STOP_AT + 2, STOP_AT + 1 + STOP_FRAMES)  # steps of the stop after its first


@pytest.fixture(scope="module")
def gp(data_root, tmp_path_factory):
    """The day_left map; day_right with the stop, as an image folder and as a noisy video."""
    root = data_root / "gardens_point_walking"
    work = tmp_path_factory.mktemp("stops")
    kmap = build_map(root / "day_left", work / "map", MapBuildConfig(spacing_m=1.0))
    files = sorted((root / "day_right").iterdir())
    folder = work / "repeated"
    folder.mkdir()
    for i, k in enumerate(ORDER):
        (folder / f"{i:06d}{files[k].suffix}").symlink_to(files[k])
    rng = np.random.default_rng(0)

    def frames():
        for k in ORDER:  # a standing camera's picture still changes by its noise
            image = cv2.resize(cv2.imread(str(files[k])), (480, 270), interpolation=cv2.INTER_AREA)
            noise = rng.normal(0.0, 2.0, image.shape)
            yield np.clip(image + noise, 0, 255).astype(np.uint8)

    video = work / "stop.mp4"
    write_video(video, frames(), fps=1.0)
    return kmap, folder, video


def _run(kmap, query: Path, cfg: LocalizeConfig, seed: int = 0):
    """``(within ±2 after the first localized step, estimates in frames, states)``."""
    steps = list(localize(make_context(kmap, cfg), query, seed=seed))
    est = np.array([s.estimate_frame for s in steps])
    states = [s.localization for s in steps]
    first = states.index("localized")
    ok = np.abs(est - ORDER) <= 2.0
    return float(ok[first:].mean()), est, states


def test_a_stop_of_repeated_frames_holds_the_estimate_where_the_vehicle_stands(gp):
    kmap, folder, _ = gp
    off = replace(LocalizeConfig().filter, stop_max_change=0.0)
    for seed in (0, 1):
        held, est, states = _run(kmap, folder, LocalizeConfig(), seed)
        coasted, _, _ = _run(kmap, folder, LocalizeConfig(filter=off), seed)
        print(f"seed {seed}: held {held:.3f}, without the hold {coasted:.3f}")
        # measured (seeds 0, 1): 1.000 / 1.000 held, 0.865 / 0.861 without
        assert held >= 0.97
        assert held >= coasted + 0.08
        assert np.all(est[HELD] == est[HELD.start])  # the belief does not move while it stands
        assert abs(est[HELD.start] - STOP_AT) <= 1.0
        assert len(set(states[HELD])) == 1  # nor does its state


def test_with_another_scorer_a_stop_is_left_to_the_motion_model(gp):
    kmap, folder, _ = gp
    steps = list(localize(make_context(kmap, LocalizeConfig(scorer="edge-ncc")), folder, seed=0))
    assert not any(s.standing for s in steps)
    assert make_context(kmap, LocalizeConfig(scorer="edge-ncc")).model.keyframe_change is None


def test_a_noisy_standing_camera_in_a_video_is_held_too(gp):
    kmap, _, video = gp
    held, est, _ = _run(kmap, video, LocalizeConfig())
    assert held >= 0.95
    assert np.ptp(est[HELD]) <= 0.5


def test_the_threshold_parts_a_standing_camera_from_a_moving_one(gp):
    """The premise of ``stop_max_change``: measured on the video's decoded frames."""
    _, _, video = gp
    from vizloc.io.sources import open_source

    scorer = make_scorer("combined")
    with open_source(video) as src:
        units = [stops.unit(scorer.describe(f.gray_image())) for f in src.frames()]
    change = np.array([1.0 - float(a @ b) for a, b in itertools.pairwise(units)])
    standing = ORDER[1:] == ORDER[:-1]
    limit = rf.RouteFilterConfig().stop_max_change
    print(f"standing ≤ {change[standing].max():.4f}, moving ≥ {change[~standing].min():.4f}")
    assert change[standing].max() < limit  # measured 0.0044 (σ 2), limit 0.006
    assert change[~standing].min() > 5 * limit
