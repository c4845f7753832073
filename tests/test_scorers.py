"""Scorers: shift search, similarity scale, subset/chunk consistency, errors, real-data floor."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.io.datasets import datasets_root
from vizloc.route.scorers import (
    EdgeNccConfig,
    EdgeNccScorer,
    PatchSadConfig,
    PatchSadScorer,
    Scorer,
)
from vizloc.route.scorers_robust import CombinedConfig, CombinedScorer, LcnScorer, zoomed
from vizloc.route.scoring import SCORER_NAMES, make_scorer


def _canvas(seed: int, height: int, width: int) -> np.ndarray:
    """A textured grey scene: random filled rectangles on a mid-grey background."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width), 110, np.uint8)
    for _ in range(int(height * width / 1500)):
        x0, y0 = int(rng.integers(0, width - 8)), int(rng.integers(0, height - 8))
        x1, y1 = x0 + int(rng.integers(6, 50)), y0 + int(rng.integers(6, 40))
        cv2.rectangle(img, (x0, y0), (x1, y1), int(rng.integers(0, 256)), thickness=-1)
    return img


def _view(canvas: np.ndarray, size_wh: tuple[int, int], dx: int, dy: int, m: int) -> np.ndarray:
    """The ``size_wh`` view of ``canvas`` whose content is moved ``dx`` right, ``dy`` down."""
    width, height = size_wh
    return canvas[m - dy : m - dy + height, m - dx : m - dx + width]


def _refs(scorer: Scorer, count: int, size_wh: tuple[int, int]) -> np.ndarray:
    return np.stack(
        [scorer.describe(_canvas(100 + i, size_wh[1], size_wh[0])) for i in range(count)]
    )


@pytest.mark.parametrize(("dx", "dy"), [(3, -1), (-5, 1), (0, 0), (6, 0)])
def test_edge_ncc_peaks_at_the_applied_shift_and_on_the_shifted_ref(dx: int, dy: int) -> None:
    scorer = EdgeNccScorer()  # 64×32, Canny at 6× = 384×192, shifts ±6 × ±1
    scale, margin = 6, 60
    size = (384, 192)
    canvas = _canvas(7, 192 + 2 * margin, 384 + 2 * margin)
    ref = scorer.describe(_view(canvas, size, 0, 0, margin))
    query = scorer.describe(_view(canvas, size, dx * scale, dy * scale, margin))
    refs = np.concatenate([_refs(scorer, 9, size), ref[None]])
    k = scorer.score(query, refs)
    assert int(np.argmax(k)) == 9
    shifts = scorer.score_shifts(query, refs[9:])[0]
    assert shifts.shape == (3, 13)
    iy, ix = np.unravel_index(int(np.argmax(shifts)), shifts.shape)
    assert (int(ix) - 6, int(iy) - 1) == (dx, dy)
    assert k[9] > 0.8 and k[9] - np.sort(k)[-2] > 0.3


@pytest.mark.parametrize("dx", [6, -3])
def test_patch_sad_peaks_at_the_applied_horizontal_shift(dx: int) -> None:
    scorer = PatchSadScorer()  # 48×24, 6-px tiles, shifts ±6
    scale, margin = 4, 40
    size = (192, 96)
    canvas = _canvas(8, 96 + 2 * margin, 192 + 2 * margin)
    ref = scorer.describe(_view(canvas, size, 0, 0, margin))
    query = scorer.describe(_view(canvas, size, dx * scale, 0, margin))
    refs = np.concatenate([ref[None], _refs(scorer, 9, size)])
    k = scorer.score(query, refs)
    assert int(np.argmax(k)) == 0
    shifts = scorer.score_shifts(query, refs[:1])[0]
    assert shifts.shape == (1, 13)
    assert int(np.argmax(shifts[0])) - 6 == dx
    if dx % 6 == 0:  # a whole tile: the same pixels, the same normalisation
        assert k[0] == 1.0


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_a_frame_scores_one_against_itself_and_far_less_against_other_scenes(name: str) -> None:
    scorer = make_scorer(name)
    refs = _refs(scorer, 12, (320, 160))
    k = scorer.score(refs[4], refs)
    assert k.dtype == np.float32 and k.shape == (12,)
    assert k[4] == pytest.approx(1.0, abs=1e-5)
    others = np.delete(k, 4)
    assert others.max() < 0.6
    assert abs(float(np.median(others))) < 0.35


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_flat_frames_give_finite_scores(name: str) -> None:
    scorer = make_scorer(name)
    black = scorer.describe(np.zeros((240, 320, 3), np.uint8))
    grey = scorer.describe(np.full((240, 320), 128, np.uint8))
    assert np.isfinite(black).all() and np.isfinite(grey).all()
    refs = np.concatenate([_refs(scorer, 4, (320, 240)), black[None], grey[None]])
    for query in (black, grey, refs[0]):
        k = scorer.score(query, refs)
        assert np.isfinite(k).all()
        assert k.max() <= 1.0 + 1e-6


def test_edge_ncc_of_a_frame_without_edges_is_exactly_zero() -> None:
    scorer = EdgeNccScorer()
    blank = scorer.describe(np.full((100, 200), 40, np.uint8))
    refs = _refs(scorer, 5, (320, 160))
    assert np.array_equal(scorer.score(blank, refs), np.zeros(5, np.float32))


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_scoring_an_index_subset_equals_full_scoring_at_those_indices(name: str) -> None:
    scorer = make_scorer(name)
    refs = _refs(scorer, 20, (256, 128))
    query = scorer.describe(_canvas(105, 128, 256)[:, ::-1])
    full = scorer.score(query, refs)
    index = np.array([5, 0, 19, 5, 12])
    subset = scorer.score(query, refs, index)
    assert subset.shape == (5,)
    assert np.allclose(subset, full[index], rtol=0, atol=1e-6)
    assert scorer.score(query, refs, np.array([], int)).shape == (0,)


def test_a_prepared_combined_query_scores_exactly_like_its_descriptor() -> None:
    scorer = make_scorer("combined")
    refs = _refs(scorer, 20, (256, 128))
    for seed in (105, 106):
        query = scorer.describe(_canvas(seed, 128, 256)[:, ::-1])
        prepared = scorer.prepare(query)  # type: ignore[attr-defined]
        assert np.array_equal(prepared.descriptor, query)
        for index in (None, np.array([5, 0, 19, 5, 12]), np.array([], int)):
            want = scorer.score(query, refs, index)
            assert np.array_equal(scorer.score(prepared, refs, index), want)
    # a query matrix of another shape is refused, naming the query
    hog, lcn = scorer._hog_lcn  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="query"):
        lcn.score_matrix(prepared.lcn[:-1], np.zeros((3, *lcn.shape_hw), np.float32))
    with pytest.raises(ConfigError, match="query"):
        hog.score_matrix(prepared.hog[:, :-1], np.zeros((3, *hog.shape_hw), np.float32))


@pytest.mark.parametrize("narrower", ["query", "map"])
def test_the_combined_scale_search_finds_a_camera_zoomed_either_way(narrower: str) -> None:
    """A camera with an 8 % narrower field of view, as the query or as the map's camera:
    the scale search lifts the true key frame's K, and hardly any other's."""
    scene = _canvas(11, 240, 480)
    near = zoomed(scene, 1.08)
    query, mapped = (near, scene) if narrower == "query" else (scene, near)
    others = [_canvas(200 + i, 240, 480) for i in range(10)]
    got = {}
    for zoom in (None, 1.055):
        scorer = CombinedScorer(CombinedConfig(zoom=zoom))
        refs = np.stack([scorer.describe(im) for im in [mapped, *others]])
        got[zoom] = scorer.score(scorer.describe(query), refs)
    without, with_search = got[None], got[1.055]
    assert with_search[0] > without[0] + 0.1  # measured 0.65 → 0.85 both ways
    assert with_search[1:].max() < without[1:].max() + 0.05
    assert int(np.argmax(with_search)) == 0


def test_the_combined_descriptor_carries_the_zoomed_view_only_with_the_scale_search() -> None:
    plain = CombinedScorer(CombinedConfig(zoom=None))
    search = CombinedScorer()
    image = _canvas(12, 120, 240)
    lcn = int(np.prod(LcnScorer().shape_hw))
    assert search.describe(image).shape[1] == plain.describe(image).shape[1] + lcn
    # the parts both share are the same numbers
    np.testing.assert_array_equal(
        search.describe(image)[:, : plain.shape_hw[1]], plain.describe(image)
    )
    with pytest.raises(ConfigError, match="zoom"):
        CombinedConfig(zoom=1.0)
    with pytest.raises(ConfigError, match="zoom_step_px"):
        CombinedConfig(zoom_step_px=0)


def test_edge_ncc_scores_from_its_query_matrix_like_from_the_descriptor() -> None:
    scorer = EdgeNccScorer()
    refs = _refs(scorer, 12, (256, 128))
    query = scorer.describe(_canvas(107, 128, 256))
    q_rows = scorer.query_matrix(query)
    sy, sx = scorer.cfg.shift_y_px, scorer.cfg.shift_x_px
    assert q_rows.shape == ((2 * sy + 1) * (2 * sx + 1), query.size)
    assert np.allclose(np.linalg.norm(q_rows, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(scorer.score_matrix(q_rows, refs), scorer.score(query, refs))


@pytest.mark.parametrize(
    ("small", "large"),
    [
        (EdgeNccScorer(EdgeNccConfig(chunk_refs=3)), EdgeNccScorer()),
        (PatchSadScorer(PatchSadConfig(chunk_refs=3)), PatchSadScorer()),
    ],
)
def test_chunked_scoring_equals_unchunked(small: Scorer, large: Scorer) -> None:
    refs = _refs(large, 20, (256, 128))
    query = large.describe(_canvas(3, 128, 256))
    index = np.arange(19, -1, -2)
    assert np.allclose(small.score(query, refs), large.score(query, refs), rtol=0, atol=1e-6)
    assert np.allclose(
        small.score(query, refs, index), large.score(query, refs, index), rtol=0, atol=1e-6
    )


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_float64_refs_score_like_float32_refs(name: str) -> None:
    scorer = make_scorer(name)
    refs = _refs(scorer, 6, (256, 128))
    k32 = scorer.score(refs[1], refs)
    k64 = scorer.score(refs[1], refs.astype(np.float64), np.arange(6))
    assert np.allclose(k32, k64, rtol=0, atol=1e-6)


def test_patch_sad_scores_are_bit_identical_across_chunks_and_subsets() -> None:
    refs = _refs(PatchSadScorer(), 15, (192, 96))
    query = refs[2] + 0.25
    full = PatchSadScorer(PatchSadConfig(chunk_refs=4)).score(query, refs)
    assert np.array_equal(full, PatchSadScorer().score(query, refs))
    assert np.array_equal(full[[3, 14]], PatchSadScorer().score(query, refs, np.array([3, 14])))


def test_edge_ncc_temporaries_stay_bounded_by_the_chunk_for_many_refs() -> None:
    scorer = EdgeNccScorer(EdgeNccConfig(chunk_refs=1024))
    rng = np.random.default_rng(0)
    refs = rng.standard_normal((12_000, 32, 64), dtype=np.float32)  # 98 MB
    query = scorer.describe(_canvas(1, 192, 384))
    tracemalloc.start()
    k = scorer.score(query, refs)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert k.shape == (12_000,)
    assert peak < 8e6  # (M, S) float32 result ≈ 1.9 MB plus one (1024, S) product


def test_make_scorer_names_the_known_scorers_when_the_name_is_unknown() -> None:
    with pytest.raises(ConfigError, match=r"patch-sad, edge-ncc") as err:
        make_scorer("sift")
    assert err.value.field == "scorer"
    with pytest.raises(ConfigError, match="EdgeNccConfig"):
        make_scorer("edge-ncc", PatchSadConfig())


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_every_named_scorer_meets_the_protocol(name: str) -> None:
    scorer = make_scorer(name)
    assert isinstance(scorer, Scorer)
    assert scorer.name == name
    desc = scorer.describe(np.zeros((50, 70, 3), np.uint8))
    assert desc.dtype == np.float32 and desc.ndim == 2


def test_bad_shapes_configs_and_indices_raise_config_errors_naming_the_field() -> None:
    scorer = EdgeNccScorer()
    refs = np.zeros((4, 32, 64), np.float32)
    with pytest.raises(ConfigError, match="index"):
        scorer.score(refs[0], refs, np.array([0, 4]))
    with pytest.raises(ConfigError, match="index"):
        scorer.score(refs[0], refs, np.array([0.5]))
    with pytest.raises(ConfigError, match="refs"):
        scorer.score(refs[0], refs[:, :16])
    with pytest.raises(ConfigError, match="query"):
        scorer.score(refs[0, :16], refs)
    with pytest.raises(ConfigError, match="shift_x_px"):
        EdgeNccConfig(size_wh_px=(16, 8), shift_x_px=8)
    with pytest.raises(ConfigError, match="patch_px"):
        PatchSadConfig(patch_px=1)
    with pytest.raises(ConfigError, match="chunk_refs"):
        PatchSadConfig(chunk_refs=0)


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path))
    assert image is not None, f"{path}: unreadable"
    return image


@pytest.fixture(scope="module")
def gardens_point_day() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """All 200 day_left frames (map) and every 4th day_right frame (queries)."""
    root = datasets_root() / "gardens_point_walking"
    ref_paths = sorted((root / "day_left").glob("Image*.jpg"))
    query_paths = sorted((root / "day_right").glob("Image*.jpg"))[::4]
    assert len(ref_paths) == 200 and len(query_paths) == 50, f"frames missing under {root}"
    return [_read(p) for p in ref_paths], [_read(p) for p in query_paths]


@pytest.mark.parametrize(("name", "floor"), [("edge-ncc", 0.45), ("patch-sad", 0.50)])
def test_gardens_point_day_left_to_day_right_accuracy_floor(
    gardens_point_day: tuple[list[np.ndarray], list[np.ndarray]], name: str, floor: float
) -> None:
    """Best match within ±2 frames of the truth for 50 day_right queries against 200 frames."""
    ref_images, query_images = gardens_point_day
    scorer = make_scorer(name)
    refs = np.stack([scorer.describe(im) for im in ref_images])
    best = np.array([np.argmax(scorer.score(scorer.describe(im), refs)) for im in query_images])
    accuracy = float(np.mean(np.abs(best - np.arange(0, 200, 4)) <= 2))
    print(f"{name}: {accuracy:.3f}")
    assert accuracy >= floor


@pytest.mark.parametrize(("name", "floor"), [("edge-ncc", 0.40), ("patch-sad", 0.25)])
def test_nordland_summer_to_winter_accuracy_floor_at_native_64x32(name: str, floor: float) -> None:
    """Best match within ±1 frame for 200 winter frames (trimmed positions 1210–1409)."""
    root = datasets_root() / "nordland_trimmed"
    summer = sorted((root / "summer").glob("images-*.png"))[1210:1410]
    winter = sorted((root / "winter").glob("images-*.png"))[1210:1410]
    assert len(summer) == len(winter) == 200, f"frames missing under {root}"
    assert [p.name for p in summer] == [p.name for p in winter]
    scorer = make_scorer(name)
    refs = np.stack([scorer.describe(_read(p)) for p in summer])
    best = np.array([np.argmax(scorer.score(scorer.describe(_read(p)), refs)) for p in winter])
    accuracy = float(np.mean(np.abs(best - np.arange(200)) <= 1))
    print(f"{name}: {accuracy:.3f}")
    assert accuracy >= floor
