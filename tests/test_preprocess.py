"""Preprocessing: grey conversion, resizing, Canny, smoothing, patch normalisation, texture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vizloc.errors import ConfigError
from vizloc.io.datasets import datasets_root
from vizloc.route.preprocess import (
    TEXTURE_MIN,
    auto_canny_thresholds,
    canny_edges,
    patch_normalise,
    resize,
    smooth,
    texture_score,
    to_gray,
)


def _scene(rng: np.random.Generator, height: int = 120, width: int = 160) -> np.ndarray:
    """A textured grey test image: random filled rectangles on a mid-grey background."""
    img = np.full((height, width), 120, np.uint8)
    for _ in range(25):
        x0, y0 = int(rng.integers(0, width - 10)), int(rng.integers(0, height - 10))
        x1, y1 = x0 + int(rng.integers(5, 40)), y0 + int(rng.integers(5, 30))
        cv2.rectangle(img, (x0, y0), (x1, y1), int(rng.integers(0, 256)), thickness=-1)
    return img


def _read_grey(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert image is not None, f"{path}: unreadable"
    return image


def test_to_gray_uses_bt601_luma_for_bgr_and_passes_grey_through() -> None:
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[0, 0] = (255, 0, 0)  # blue
    bgr[0, 1] = (0, 255, 0)  # green
    bgr[0, 2] = (0, 0, 255)  # red
    gray = to_gray(bgr)
    assert gray.shape == (2, 3) and gray.dtype == np.uint8
    assert gray[0].tolist() == [29, 150, 76]  # 0.114, 0.587, 0.299 × 255
    grey_in = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert np.array_equal(to_gray(grey_in), grey_in)
    assert np.array_equal(to_gray(grey_in[:, :, None]), grey_in)
    bgra = np.dstack([bgr, np.full((2, 3), 7, np.uint8)])
    assert np.array_equal(to_gray(bgra), gray)


def test_to_gray_clips_float_input_to_0_255() -> None:
    assert to_gray(np.array([[-5.0, 300.0, 12.7]])).tolist() == [[0, 255, 12]]


def test_to_gray_rejects_a_non_image_naming_the_parameter() -> None:
    with pytest.raises(ConfigError, match="image"):
        to_gray(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ConfigError, match="image"):
        to_gray(np.zeros(5, np.uint8))


def test_resize_shrinks_by_area_averaging_to_the_exact_size() -> None:
    img = np.array([[0, 4, 8, 8], [4, 0, 8, 8]], np.uint8)
    out = resize(img, (2, 1))
    assert out.shape == (1, 2)
    assert out.tolist() == [[2, 8]]
    assert resize(img, (8, 4)).shape == (4, 8)
    with pytest.raises(ConfigError, match="size_wh_px"):
        resize(img, (0, 3))


def test_canny_marks_a_vertical_step_only_next_to_the_step() -> None:
    img = np.zeros((40, 40), np.uint8)
    img[:, 20:] = 200
    edges = canny_edges(img, 50, 150)
    assert set(np.unique(edges).tolist()) == {0, 255}
    cols = np.nonzero(edges.any(axis=0))[0]
    assert cols.min() >= 19 and cols.max() <= 20
    assert edges[5:35, 19:21].any(axis=1).all()  # the edge runs down the whole step


def test_auto_canny_finds_no_edges_in_a_flat_or_faintly_noisy_frame() -> None:
    rng = np.random.default_rng(3)
    noisy = np.clip(60 + rng.normal(0, 1.0, (60, 80)), 0, 255).astype(np.uint8)
    assert canny_edges(np.full((60, 80), 60, np.uint8)).max() == 0
    assert canny_edges(noisy).max() == 0
    low, high = auto_canny_thresholds(noisy)
    assert high == 20.0 and low == pytest.approx(8.0)


def test_canny_requires_both_thresholds_in_order() -> None:
    img = np.zeros((8, 8), np.uint8)
    with pytest.raises(ConfigError, match="low/high"):
        canny_edges(img, 10, None)
    with pytest.raises(ConfigError, match="low/high"):
        canny_edges(img, 100, 10)


def test_smooth_keeps_the_total_and_spreads_a_point() -> None:
    img = np.zeros((31, 31), np.uint8)
    img[15, 15] = 100
    out = smooth(img, 2.0)
    assert out.dtype == np.float32
    assert out.sum() == pytest.approx(100.0, rel=1e-4)
    assert out[15, 15] == pytest.approx(100 / (2 * np.pi * 4), rel=0.05)
    assert np.array_equal(smooth(img, 0.0), img.astype(np.float32))
    with pytest.raises(ConfigError, match="sigma_px"):
        smooth(img, -1.0)


def _tiles(img: np.ndarray, p: int) -> list[np.ndarray]:
    return [
        img[r : r + p, c : c + p]
        for r in range(0, img.shape[0], p)
        for c in range(0, img.shape[1], p)
    ]


def test_patch_normalise_gives_every_tile_zero_mean_and_unit_std() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 50)).astype(np.uint8)  # ragged last row/column of tiles
    out = patch_normalise(img, 8)
    assert out.shape == img.shape and out.dtype == np.float32
    tiles = _tiles(out, 8)
    assert len(tiles) == 5 * 7
    for tile in tiles:
        assert abs(float(tile.mean())) < 1e-5
        assert float(tile.std()) == pytest.approx(1.0, abs=1e-5)


def test_patch_normalise_maps_flat_tiles_to_zero_without_nan() -> None:
    img = np.full((16, 16), 200, np.uint8)
    img[8:, 8:] = np.arange(64, dtype=np.uint8).reshape(8, 8)
    out = patch_normalise(img, 8)
    assert np.isfinite(out).all()
    assert np.all(out[:8, :] == 0) and np.all(out[8:, :8] == 0)
    assert float(out[8:, 8:].std()) == pytest.approx(1.0, abs=1e-5)


def test_patch_normalise_of_a_stack_equals_normalising_each_image() -> None:
    rng = np.random.default_rng(1)
    stack = rng.normal(0, 30, (3, 24, 48))
    out = patch_normalise(stack, 6)
    for i in range(3):
        assert np.allclose(out[i], patch_normalise(stack[i], 6), atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    height=st.integers(1, 40),
    width=st.integers(1, 40),
    patch=st.integers(1, 12),
    seed=st.integers(0, 2**31),
)
def test_patch_normalise_tiles_are_zero_mean_and_unit_or_zero_std(
    height: int, width: int, patch: int, seed: int
) -> None:
    img = np.random.default_rng(seed).integers(0, 4, (height, width)).astype(np.uint8)
    out = patch_normalise(img, patch)
    assert np.isfinite(out).all()
    for tile in _tiles(out, patch):
        assert abs(float(tile.mean())) < 1e-5
        std = float(tile.std())
        assert std == pytest.approx(0.0, abs=1e-6) or std == pytest.approx(1.0, abs=1e-5)


def test_patch_normalise_rejects_a_zero_patch() -> None:
    with pytest.raises(ConfigError, match="patch_px"):
        patch_normalise(np.zeros((4, 4)), 0)


def test_texture_score_is_zero_for_blank_frames_and_high_for_a_scene() -> None:
    rng = np.random.default_rng(2)
    assert texture_score(np.zeros((480, 640, 3), np.uint8)) == 0.0
    assert texture_score(np.full((480, 640), 90, np.uint8)) == 0.0
    assert texture_score(_scene(rng)) > 4 * TEXTURE_MIN


def test_texture_score_does_not_depend_on_resolution() -> None:
    scene = _scene(np.random.default_rng(4), 240, 480)
    big = cv2.resize(scene, (1920, 960), interpolation=cv2.INTER_NEAREST)
    assert texture_score(big) == pytest.approx(texture_score(scene), rel=0.05)


def test_texture_threshold_separates_nordland_tunnel_frames_from_daylight_frames() -> None:
    folder = datasets_root() / "nordland_trimmed" / "summer"
    # In a tunnel run listed in SOURCES.md (11920–12030) and daylight frames after it.
    tunnel = [folder / f"images-{i:05d}.png" for i in range(11930, 12030, 10)]
    daylight = [folder / f"images-{i:05d}.png" for i in range(12500, 13500, 50)]
    for path in (*tunnel, *daylight):
        assert path.is_file(), f"{path} is missing"
    tunnel_scores = [texture_score(_read_grey(p)) for p in tunnel]
    day_scores = [texture_score(_read_grey(p)) for p in daylight]
    assert max(tunnel_scores) < TEXTURE_MIN < min(day_scores)


@settings(max_examples=60, deadline=None)
@given(
    h_src=st.integers(16, 600),
    w_src=st.integers(16, 800),
    size=st.sampled_from([(128, 64), (64, 32), (48, 24), (32, 16)]),
    seed=st.integers(0, 2**16),
)
def test_resize_gives_opencvs_area_average_bit_for_bit(
    h_src: int, w_src: int, size: tuple[int, int], seed: int
) -> None:
    # resize repeats rows or columns where that turns a fractional area average into an
    # integer one (640×480 → 128×64); the result must be exactly OpenCV's own.
    image = np.random.default_rng(seed).integers(0, 256, (h_src, w_src), dtype=np.uint8)
    want = cv2.resize(
        image,
        size,
        interpolation=cv2.INTER_AREA if size[0] <= w_src and size[1] <= h_src else cv2.INTER_LINEAR,
    )
    assert np.array_equal(resize(image, size), want)


@pytest.mark.parametrize("shape", [(480, 640), (960, 640), (480, 1280), (240, 320), (480, 640, 3)])
def test_resize_of_the_repeated_cases_is_opencvs_area_average(shape: tuple[int, ...]) -> None:
    image = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    for size in ((128, 64), (64, 32)):
        want = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        assert np.array_equal(resize(image, size), want)
