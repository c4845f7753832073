"""A query camera of another scale or aspect ratio than the map's camera.

``query_scale``: a cropped Gardens Point camera localizes like the uncropped one when its frames
are described at the crop's scale. ``query_aspect``: a camera that records only the central
75 % of the rows localizes like the whole frame when its frames are fitted to the map's aspect
(the same horizontal field of view); ``fit_aspect`` crops and mirrors rows about the centre.
Both through the thread and the child-process describers and the CLI; bad values are errors
naming the key."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.preprocess import fit_aspect
from vizloc.route.run import config_from_meta
from vizloc.route.scorers_robust import CombinedScorer
from vizloc.route.truth import IndexTruth

FRAMES = 200  # the whole drive: the crop costs most over frames ~170–185
MARGIN = 0.04  # of each side: a crop of 8 % of each dimension, a zoom of 1 / 0.92


def _cropped(image: np.ndarray) -> np.ndarray:
    """A camera with MARGIN of each side cut off (enlarged back: a narrower field of view)."""
    h, w = image.shape[:2]
    dy, dx = int(MARGIN * h), int(MARGIN * w)
    return cv2.resize(image[dy : h - dy, dx : w - dx], (w, h), interpolation=cv2.INTER_AREA)


def _central_rows(image: np.ndarray) -> np.ndarray:
    """A camera of the same horizontal field of view that records only the central 75 % of
    the rows (960×540 → 960×405)."""
    h = image.shape[0]
    return image[h // 8 : h - h // 8]


def _through(src: Path, out: Path, camera: Callable[[np.ndarray], np.ndarray]) -> Path:
    """The first FRAMES frames of ``src`` through ``camera``, as PNG files in ``out``."""
    out.mkdir()
    for i, path in enumerate(sorted(src.iterdir())[:FRAMES]):
        cv2.imwrite(str(out / f"{i:06d}.png"), camera(cv2.imread(str(path), cv2.IMREAD_COLOR)))
    return out


@pytest.fixture(scope="module")
def gp(data_root, tmp_path_factory):
    """The day_right map, and day_left through a camera with an 8 % crop and through one
    that records the central rows only."""
    root = data_root / "gardens_point_walking"
    work = tmp_path_factory.mktemp("camera")
    kmap = build_map(root / "day_right", work / "map", MapBuildConfig(spacing_m=1.0))
    crop = _through(root / "day_left", work / "crop8", _cropped)
    return kmap, crop, _through(root / "day_left", work / "rows75", _central_rows)


def _within(kmap, query: Path, cfg: LocalizeConfig, seed: int) -> tuple[float, list[float]]:
    ctx = make_context(kmap, cfg, IndexTruth(kmap, tolerance=2.0))
    steps = list(localize(ctx, query, seed=seed))
    first = next(i for i, s in enumerate(steps) if s.localization == "localized")
    errors = np.array([s.error for s in steps[first:]])
    return float(np.mean(errors <= 2.0)), [s.estimate_s_m for s in steps]


def test_the_crop_described_at_its_scale_localizes_like_the_original_camera(gp):
    kmap, cropped, _ = gp
    for seed in (0, 1):
        plain, _ = _within(kmap, cropped, LocalizeConfig(), seed)
        scaled, _ = _within(kmap, cropped, LocalizeConfig(query_scale=1 - 2 * MARGIN), seed)
        print(f"seed {seed}: scale 1 {plain:.3f}, scale 0.92 {scaled:.3f}")
        # measured (seeds 0, 1): 0.852 / 0.878 at scale 1, 0.985 / 0.974 at 0.92
        assert scaled >= 0.95
        assert scaled >= plain + 0.05


def test_the_child_process_describes_at_the_same_scale(gp):
    kmap, cropped, _ = gp
    _, here = _within(kmap, cropped, LocalizeConfig(query_scale=0.92, frame_worker="thread"), 0)
    _, child = _within(kmap, cropped, LocalizeConfig(query_scale=0.92, frame_worker="process"), 0)
    assert child == here


def test_scale_one_describes_exactly_as_before():
    scorer = CombinedScorer()
    image = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    assert np.array_equal(scorer.describe(image, scale=1.0), scorer.describe(image))
    assert not np.array_equal(scorer.describe(image, scale=0.92), scorer.describe(image))


def test_the_cli_takes_the_scale_and_refuses_a_bad_one(gp, tmp_path):
    kmap, cropped, _ = gp
    cmd = [sys.executable, "-m", "vizloc.cli.main", "localize", "--map", str(kmap.path)]
    cmd += [str(cropped)]
    cmd += ["--truth", "index", "--stop", "30"]
    ok = subprocess.run([*cmd, "--query-scale", "0.92", "-o", str(tmp_path / "run")], text=True)
    assert ok.returncode == 0 and (tmp_path / "run" / "metrics.json").is_file()
    bad = subprocess.run(
        [*cmd, "--query-scale", "3", "-o", str(tmp_path / "bad")], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "query_scale" in bad.stderr
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("value", [0.3, 2.5])
def test_a_query_scale_out_of_range_is_an_error_naming_it(value):
    with pytest.raises(ConfigError, match="query_scale"):
        LocalizeConfig(query_scale=value).validate()


def test_a_scale_with_a_scorer_that_cannot_scale_is_an_error():
    with pytest.raises(ConfigError, match="query_scale: the patch-sad scorer"):
        LocalizeConfig(scorer="patch-sad", query_scale=0.9).validate()


def test_the_map_knows_its_frames_aspect(gp):
    kmap, _, _ = gp
    assert kmap.frame_aspect == pytest.approx(960 / 540)


def test_a_wider_camera_fitted_to_the_map_aspect_localizes_like_the_whole_frame(gp):
    kmap, _, rows = gp
    for seed in (0, 1):
        fitted, _ = _within(kmap, rows, LocalizeConfig(), seed)
        stretched, _ = _within(kmap, rows, LocalizeConfig(query_aspect="stretch"), seed)
        print(f"seed {seed}: fit {fitted:.3f}, stretch {stretched:.3f}")
        # measured (seeds 0, 1): fit 0.990 / 0.985, stretch 0.827 / 0.867
        assert fitted >= 0.95
        assert fitted >= stretched + 0.05


def test_the_child_process_fits_the_aspect_alike(gp):
    kmap, _, rows = gp
    _, here = _within(kmap, rows, LocalizeConfig(frame_worker="thread"), 0)
    _, child = _within(kmap, rows, LocalizeConfig(frame_worker="process"), 0)
    assert child == here


def test_fit_aspect_mirrors_rows_of_a_wider_frame_and_crops_a_taller_one():
    image = np.random.default_rng(0).integers(0, 255, (90, 160), dtype=np.uint8)
    padded = fit_aspect(image, 4 / 3)  # 160×90 → 160×120: 15 mirrored rows above, 15 below
    assert padded.shape == (120, 160)
    assert np.array_equal(padded[15:105], image)
    assert np.array_equal(padded[:15], image[:15][::-1])
    assert np.array_equal(padded[105:], image[-15:][::-1])
    cropped = fit_aspect(image, 16 / 6)  # 160×90 → 160×60: the central rows
    assert np.array_equal(cropped, image[15:75])
    colour = np.dstack([image] * 3)
    assert fit_aspect(colour, 4 / 3).shape == (120, 160, 3)


def test_the_same_aspect_is_described_as_it_is():
    image = np.zeros((540, 960), np.uint8)
    assert fit_aspect(image, 960 / 540) is image
    assert fit_aspect(image, 960 / 541) is image  # within a row or two of rounding


def test_the_cli_takes_the_aspect_and_refuses_a_bad_one(gp, tmp_path):
    kmap, _, rows = gp
    cmd = [sys.executable, "-m", "vizloc.cli.main", "localize", "--map", str(kmap.path)]
    cmd += [str(rows), "--truth", "index", "--stop", "30"]
    ok = subprocess.run([*cmd, "--query-aspect", "stretch", "-o", str(tmp_path / "run")])
    assert ok.returncode == 0 and (tmp_path / "run" / "metrics.json").is_file()
    bad = subprocess.run(
        [*cmd, "--query-aspect", "zoom", "-o", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "query_aspect: must be one of fit, stretch" in bad.stderr
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("value", ["zoom", "", "FIT"])
def test_an_unknown_query_aspect_is_an_error_naming_it(value):
    with pytest.raises(ConfigError, match="query_aspect"):
        LocalizeConfig(query_aspect=value).validate()


def test_a_bad_aspect_ratio_is_an_error():
    with pytest.raises(ConfigError, match="aspect_wh"):
        fit_aspect(np.zeros((4, 4), np.uint8), 0.0)


def test_a_run_stored_before_the_setting_keeps_its_stretched_frames():
    stored = asdict(LocalizeConfig())
    assert config_from_meta(stored).query_aspect == "fit"
    del stored["query_aspect"]  # a store written before query_aspect existed
    assert config_from_meta(stored).query_aspect == "stretch"
