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
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.truth import IndexTruth
from vizloc.run import metrics as mx

# Floors of the older scorers with the current filter, a few points under the values measured
# on these H.264 videos (seed 0): patch-sad day 0.883 (0.959 before the motion noise was
# halved), patch-sad night 0.492 (0.525 before ω was scaled by the map's texture), edge-ncc
# night 0.972.
PATCH_DAY_FLOOR = 0.85
PATCH_NIGHT_FLOOR = 0.46
EDGE_NIGHT_FLOOR = 0.92


def encode(folder: Path, out: Path, start: int = 0, stop: int | None = None) -> Path:
    with open_source(folder, fps=1.0) as src:
        write_video(
            out, (f.image for f in src.frames(start=start, stop=stop)), fps=1.0, codec="h264"
        )
    return out


def filter_summary(kmap, query: Path, scorer: str, tol: float) -> dict:
    ctx = make_context(kmap, LocalizeConfig(scorer=scorer), IndexTruth(kmap, tolerance=tol))
    errors, conv = [], []
    for step in localize(ctx, query, seed=0):
        errors.append(step.error)
        conv.append(step.converged)
    s = mx.summarize_visual(np.asarray(errors, dtype=float), np.asarray(conv), tol, "frames")
    print(
        f"{scorer}: converged at {s['converged_at_frame']}, "
        f"{s['fraction_within_tolerance_after_convergence']:.3f} after convergence, "
        f"{s['fraction_within_tolerance']:.3f} over all frames"
    )
    return s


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
    s = filter_summary(kmap, vids["day_right"], "combined", 2.0)  # measured 0.980, at frame 4
    assert s["converged_at_frame"] is not None and s["converged_at_frame"] <= 15
    assert s["fraction_within_tolerance_after_convergence"] >= 0.95
    # the filter beats the single-frame best match
    from vizloc.route.evaluate import score_matrix

    k, frames = score_matrix(kmap, "combined", vids["day_right"], 0, None)
    single = np.abs(kmap.frame_index[single_frame_best(k)] - frames) <= 2
    print(f"single frame {single.mean():.3f}")
    assert s["fraction_within_tolerance"] > single.mean() + 0.1
    s_patch = filter_summary(kmap, vids["day_right"], "patch-sad", 2.0)
    assert s_patch["fraction_within_tolerance_after_convergence"] >= PATCH_DAY_FLOOR


def test_gardens_point_day_right_to_night_right(gp):
    work, vids = gp
    kmap = build_map(vids["day_right"], work / "map_dr", MapBuildConfig(spacing_m=1.0))
    s = filter_summary(kmap, vids["night_right"], "combined", 2.0)
    s_patch = filter_summary(kmap, vids["night_right"], "patch-sad", 2.0)
    s_edge = filter_summary(kmap, vids["night_right"], "edge-ncc", 2.0)
    # measured: combined 1.000 after convergence (frame 9), 0.995 over all frames
    assert s["fraction_within_tolerance_after_convergence"] >= 0.96
    assert s["fraction_within_tolerance"] >= 0.95
    assert s_patch["fraction_within_tolerance_after_convergence"] >= PATCH_NIGHT_FLOOR
    assert s_edge["fraction_within_tolerance_after_convergence"] >= EDGE_NIGHT_FLOOR


def test_nordland_summer_to_winter_1000_frames(data_root, tmp_path):
    root = data_root / "nordland_trimmed"
    summer = encode(root / "summer", tmp_path / "summer.mp4", 1000, 2000)
    winter = encode(root / "winter", tmp_path / "winter.mp4", 1000, 2000)
    kmap = build_map(summer, tmp_path / "map", MapBuildConfig(spacing_m=1.0))
    s = filter_summary(kmap, winter, "combined", 1.0)  # measured 0.977 (frame 16), 0.961 all
    assert s["frames"] == 1000
    assert s["fraction_within_tolerance_after_convergence"] >= 0.94
    assert s["fraction_within_tolerance"] >= 0.92


def test_a_nordland_query_that_drives_off_the_end_of_the_map_is_said_to_be_beyond_it(
    data_root, tmp_path
):
    # map: summer frames [0, 400); query: winter frames [250, 550), so its last 150 frames lie
    # beyond the map's end
    root = data_root / "nordland_trimmed"
    images = sorted(p for p in (root / "summer").iterdir() if p.suffix == ".png")
    ref = tmp_path / "ref"
    ref.mkdir()
    for i, p in enumerate(images[:400]):
        (ref / f"{i:05d}.png").symlink_to(p)
    winter = sorted(p for p in (root / "winter").iterdir() if p.suffix == ".png")
    query = tmp_path / "query"
    query.mkdir()
    for i, p in enumerate(winter[250:550]):
        (query / f"{i:05d}.png").symlink_to(p)
    kmap = build_map(ref, tmp_path / "map", MapBuildConfig(spacing_m=1.0))
    ctx = make_context(kmap, LocalizeConfig())
    outside, wrong = [], []
    for seed in range(4):  # one seed's shares move by a few points with its random stream
        steps = list(localize(ctx, query, seed=seed))
        on_map = steps[:150]
        beyond = steps[160:]  # more than the filter's margin past the end (5 key frames)
        localized = [s.localization == "localized" for s in on_map]
        assert any(localized) and not any(s.outside_map for s in on_map[localized.index(True) :])
        outside.append(np.mean([s.outside_map for s in beyond]))
        wrong.append(np.mean([s.localization == "localized" for s in beyond]))
        assert all(s.estimate_s_m >= kmap.s_m[-1] for s in beyond if s.outside_map)
        assert all(s.estimate_s_m < kmap.s_m[-1] for s in beyond if not s.outside_map)
    # measured (seeds 0-3): 69-72 % of these steps beyond the end; the rest hold a mode on the
    # map (winter frames 507-535 at summer frames 221-227, which match well), localized on
    # 0-6.4 % of the steps (2.5 % on average)
    assert np.mean(outside) >= 0.65
    assert np.mean(wrong) <= 0.05
