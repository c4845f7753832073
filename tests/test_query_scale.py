"""A query camera of another scale (LocalizeConfig.query_scale): a cropped Gardens Point camera
localizes like the uncropped one when its frames are described at the crop's scale, through
the thread and the child-process describers and the CLI; bad values are errors naming it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.scorers_robust import CombinedScorer
from vizloc.route.truth import IndexTruth

FRAMES = 200  # the whole drive: the crop costs most over frames ~170–185
MARGIN = 0.04  # of each side: a crop of 8 % of each dimension, a zoom of 1 / 0.92


def _cropped_folder(src: Path, out: Path, margin: float) -> Path:
    """The first FRAMES frames of ``src`` through a camera with ``margin`` of each side cut
    off (enlarged back: a narrower field of view)."""
    out.mkdir()
    for i, path in enumerate(sorted(src.iterdir())[:FRAMES]):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        h, w = image.shape[:2]
        dy, dx = int(margin * h), int(margin * w)
        image = cv2.resize(image[dy : h - dy, dx : w - dx], (w, h), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / f"{i:06d}.png"), image)
    return out


@pytest.fixture(scope="module")
def gp(data_root, tmp_path_factory):
    """The day_right map, and day_left through a camera with an 8 % crop."""
    root = data_root / "gardens_point_walking"
    work = tmp_path_factory.mktemp("scale")
    kmap = build_map(root / "day_right", work / "map", MapBuildConfig(spacing_m=1.0))
    return kmap, _cropped_folder(root / "day_left", work / "crop8", MARGIN), work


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
