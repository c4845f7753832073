"""Regression floors on the real datasets, through the video path (H.264 files encoded here).

The floors sit a few points under what ``vizloc eval`` measures on the image folders, so that
a real regression fails while codec noise does not. The data is read from the datasets folder
(``VIZLOC_DATASETS`` or ../shared/data); the videos are written to a temporary folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vizloc.io.sources import open_source, probe
from vizloc.io.videoio import write_video
from vizloc.route.baselines import single_frame_best
from vizloc.route.engine import IndexTruth, LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.run import metrics as mx


def encode(folder: Path, out: Path, start: int = 0, stop: int | None = None) -> Path:
    with open_source(folder, fps=1.0) as src:
        write_video(
            out, (f.image for f in src.frames(start=start, stop=stop)), fps=1.0, codec="h264"
        )
    return out


def filter_summary(kmap, query: Path, scorer: str, tol: float) -> dict:
    ctx = make_context(kmap, LocalizeConfig(scorer=scorer), IndexTruth(kmap, tolerance=tol))
    errors, conv, scores = [], [], []
    for step in localize(ctx, query, seed=0):
        errors.append(step.error)
        conv.append(step.converged)
        if step.step == 0:
            scores.append(step.scores)
    return mx.summarize_visual(np.asarray(errors, dtype=float), np.asarray(conv), tol, "frames")


@pytest.fixture(scope="module")
def gp(data_root, tmp_path_factory):
    root = data_root / "gardens_point_walking"
    work = tmp_path_factory.mktemp("gp")
    vids = {
        name: encode(root / name, work / f"{name}.mp4")
        for name in ("day_left", "day_right", "night_right")
    }
    return work, vids


def test_gardens_point_videos_decode_as_h264_with_200_frames(gp):
    _, vids = gp
    meta = probe(vids["day_left"])
    assert meta.codec == "h264" and meta.frames == 200 and (meta.width, meta.height) == (960, 540)


def test_gardens_point_day_left_to_day_right(gp):
    work, vids = gp
    kmap = build_map(vids["day_left"], work / "map_dl", MapBuildConfig(spacing_m=1.0))
    s = filter_summary(kmap, vids["day_right"], "patch-sad", 2.0)
    assert s["converged_at_frame"] is not None and s["converged_at_frame"] <= 15
    assert s["fraction_within_tolerance_after_convergence"] >= 0.95
    # the filter beats the single-frame best match
    from vizloc.route.evaluate import score_matrix

    k, frames = score_matrix(kmap, "patch-sad", vids["day_right"], 0, None)
    single = np.abs(kmap.frame_index[single_frame_best(k)] - frames) <= 2
    assert s["fraction_within_tolerance"] > single.mean() + 0.2


def test_gardens_point_day_right_to_night_right(gp):
    work, vids = gp
    kmap = build_map(vids["day_right"], work / "map_dr", MapBuildConfig(spacing_m=1.0))
    s_patch = filter_summary(kmap, vids["night_right"], "patch-sad", 2.0)
    s_edge = filter_summary(kmap, vids["night_right"], "edge-ncc", 2.0)
    assert s_patch["fraction_within_tolerance_after_convergence"] >= 0.5
    assert s_edge["fraction_within_tolerance_after_convergence"] >= 0.9


def test_nordland_summer_to_winter_1000_frames(data_root, tmp_path):
    root = data_root / "nordland_trimmed"
    summer = encode(root / "summer", tmp_path / "summer.mp4", 1000, 2000)
    winter = encode(root / "winter", tmp_path / "winter.mp4", 1000, 2000)
    kmap = build_map(summer, tmp_path / "map", MapBuildConfig(spacing_m=1.0))
    s = filter_summary(kmap, winter, "patch-sad", 1.0)
    assert s["frames"] == 1000
    assert s["fraction_within_tolerance_after_convergence"] >= 0.9
