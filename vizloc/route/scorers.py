"""Image-to-map scorers: one query frame against every key frame of a map gives K(t).

A scorer turns a frame into a small float32 descriptor (:meth:`Scorer.describe`) and scores a
query descriptor against a stack of map descriptors ``refs (M, h, w)`` in one vectorised call
(:meth:`Scorer.score`), returning one similarity per key frame, **higher = better**, 1 for
identical images and near 0 for unrelated ones. The particle filter turns K into a likelihood;
mind the scale on real data (bench/scorer_accuracy.py pairs, medians over queries):

    scorer     K at the true frame   K over all frames   std of K over frames (per query)
    edge-ncc   0.36-0.38             0.15-0.18           0.085-0.11
    patch-sad  0.10-0.22             0.055-0.10          0.055-0.063

so the contrast lives in a few hundredths to tenths: a per-frame standardisation of K (z-scores
over the key frames) makes one likelihood temperature fit both scorers.

Both scorers compare the *central window* of each reference (``shift_x_px``/``shift_y_px``
pixels cut from every side) with the equally sized windows of the query at every offset
``(dx, dy)`` in ``[-shift_x_px, shift_x_px] × [-shift_y_px, shift_y_px]``, and keep the best
offset: a template search that tolerates the camera being a little off the mapped line.
References are processed in chunks of ``chunk_refs`` so temporaries stay small for any M.

``edge-ncc`` — the image correlation of Schlachtman (2010) §3.2.4: grey → Canny edges (at
``edge_scale`` × the descriptor size, thresholds from the image's gradient quantiles) →
Gaussian blur (tolerance to small misalignment) → area-downsample to ``size_wh_px``. The score is
the zero-mean normalised cross-correlation

    K_m = max_s  Σ_p (r_m(p) - r̄_m)(q_s(p) - q̄_s) / (‖r_m - r̄_m‖ ‖q_s - q̄_s‖),

over the window pixels p. ``describe`` already normalises the central window of every descriptor
(zero mean, unit L2 norm), so scoring is one matrix product ``R (M, h·w) @ Q (h·w, S)`` with the
S shifted, normalised query windows zero-padded to full size. K ∈ [-1, 1]; a flat window
(no edges) correlates 0 with everything.

``patch-sad`` — SeqSLAM's image difference (Milford & Wyeth, ICRA 2012): grey → area-downsample to
``size_wh_px`` → patch normalisation (``patch_px`` tiles to zero mean, unit std) → mean absolute
difference D over the window, minimised over horizontal shifts (``shift_y_px`` is 0 by default).
It is mapped to

    K_m = 1 - min_s D_{m,s} / E[D],  E[D] = 2/√π ≈ 1.128,

the expected |a - b| of two independent unit-variance Gaussians, so unrelated images score ≈ 0 and
identical ones 1. For speed the differences are taken on descriptors quantised to 1/16 std in
uint8 (``cv2.absdiff``; the range is -8 … +7.94 std, and a patch-normalised tile of n pixels
never exceeds √(n-1) std, so tiles up to 8×8 never saturate); the sums are integers, so chunked,
subset and full scoring agree bit for bit.

Defaults were chosen on three pairs of different character (bench/scorer_accuracy.py: Gardens
Point day→day with a lateral offset, day→night, Nordland summer→winter at 64×32 native): a
shift range of about ±10 % of the width (lateral offsets between traversals), Canny keeping only
the strongest 5 % of gradients (snow, foliage and night noise give many weak edges).

``combined`` — the default, in :mod:`vizloc.route.scorers_robust`: HOG and local-contrast NCC on one
frame, K a fixed weighted sum of the two.

References
----------
M. P. Schlachtman, "Monocular vision and image correlation to accomplish autonomous
localization", MS thesis, Cal Poly San Luis Obispo, 2010.
M. J. Milford, G. F. Wyeth, "SeqSLAM: Visual route-based navigation for sunny summer days and
stormy winter nights", ICRA 2012.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from vizloc.errors import ConfigError
from vizloc.route.preprocess import (
    auto_canny_thresholds,
    patch_normalise,
    resize,
    smooth,
    to_gray,
)

_SAD_LEVELS_PER_STD = 16.0  # uint8 quantisation of patch-normalised values: 1/16 std steps
_EXPECTED_ABS_DIFF = 2.0 / np.sqrt(np.pi)  # E|a - b| for independent a, b ~ N(0, 1)


@runtime_checkable
class Scorer(Protocol):
    """Describes frames and scores one query descriptor against many map descriptors."""

    name: str
    cfg: Any  # the scorer's config dataclass (EdgeNccConfig or PatchSadConfig)

    @property
    def shape_hw(self) -> tuple[int, int]:
        """Descriptor shape ``(h, w)``."""
        ...

    def describe(self, image: np.ndarray) -> np.ndarray:
        """One BGR or grey frame (any size) → ``(h, w)`` float32 descriptor."""
        ...

    def score(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """Similarity K of ``query (h, w)`` to ``refs (M, h, w)``: ``(M,)`` or ``(S,)`` float32.

        ``index`` (S,) int selects the key frames to score; higher = better.
        """
        ...


def _check_size(field: str, size_wh_px: tuple[int, int], shift_x: int, shift_y: int) -> None:
    width, height = size_wh_px
    if width < 4 or height < 4:
        raise ConfigError(field, f"descriptor must be at least 4×4 px, got {size_wh_px}")
    if shift_x < 0 or 2 * shift_x > width - 2:
        raise ConfigError("shift_x_px", f"must be in [0, {(width - 2) // 2}], got {shift_x}")
    if shift_y < 0 or 2 * shift_y > height - 2:
        raise ConfigError("shift_y_px", f"must be in [0, {(height - 2) // 2}], got {shift_y}")


def _check_chunk(chunk_refs: int) -> None:
    if chunk_refs < 1:
        raise ConfigError("chunk_refs", f"must be >= 1, got {chunk_refs}")


@dataclass(frozen=True)
class EdgeNccConfig:
    """Edge-image normalised cross-correlation (the thesis's image correlation).

    size_wh_px: descriptor (width, height) in pixels; every frame is resized to it.
    edge_scale: Canny runs at ``edge_scale × size_wh_px`` (edges of the scene's structure,
        not of leaves and sensor noise), then the edge map is area-averaged down.
    canny_quantile: quantile of the gradient magnitude used as Canny's high threshold.
    blur_sigma_px: Gaussian blur of the edge map, in descriptor pixels.
    shift_x_px, shift_y_px: ± search range of the query offset, in descriptor pixels.
    chunk_refs: references per matrix product (memory ≈ chunk × h·w × 4 bytes).
    """

    size_wh_px: tuple[int, int] = (64, 32)
    edge_scale: int = 6
    canny_quantile: float = 0.95
    blur_sigma_px: float = 0.5
    shift_x_px: int = 6
    shift_y_px: int = 1
    chunk_refs: int = 4096

    def __post_init__(self) -> None:
        _check_size("size_wh_px", self.size_wh_px, self.shift_x_px, self.shift_y_px)
        if not 1 <= self.edge_scale <= 16:
            raise ConfigError("edge_scale", f"must be in [1, 16], got {self.edge_scale}")
        if not 0.0 < self.canny_quantile < 1.0:
            raise ConfigError("canny_quantile", f"must be in (0, 1), got {self.canny_quantile}")
        if not self.blur_sigma_px >= 0:
            raise ConfigError("blur_sigma_px", f"must be >= 0, got {self.blur_sigma_px}")
        _check_chunk(self.chunk_refs)


@dataclass(frozen=True)
class PatchSadConfig:
    """SeqSLAM-style patch-normalised sum of absolute differences.

    size_wh_px: low-resolution grey image (width, height) in pixels.
    patch_px: side of the patch-normalisation tiles, pixels.
    shift_x_px, shift_y_px: ± search range of the query offset, in descriptor pixels.
    chunk_refs: references per vectorised block.
    """

    size_wh_px: tuple[int, int] = (48, 24)
    patch_px: int = 6
    shift_x_px: int = 6
    shift_y_px: int = 0
    chunk_refs: int = 512

    def __post_init__(self) -> None:
        _check_size("size_wh_px", self.size_wh_px, self.shift_x_px, self.shift_y_px)
        if not 2 <= self.patch_px <= min(self.size_wh_px):
            raise ConfigError(
                "patch_px", f"must be in [2, {min(self.size_wh_px)}], got {self.patch_px}"
            )
        _check_chunk(self.chunk_refs)


def check_refs(
    query: np.ndarray, refs: np.ndarray, index: np.ndarray | None, shape_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    q = check_query(query, shape_hw)
    return (q, *check_ref_stack(refs, index, shape_hw))


def check_query(query: np.ndarray, shape_hw: tuple[int, int]) -> np.ndarray:
    q = np.asarray(query, dtype=np.float32)
    if q.shape != shape_hw:
        raise ConfigError("query", f"expected descriptor shape {shape_hw}, got {q.shape}")
    return q


def check_ref_stack(
    refs: np.ndarray, index: np.ndarray | None, shape_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray | None]:
    r = refs if isinstance(refs, np.ndarray) else np.asarray(refs, dtype=np.float32)
    if r.ndim != 3 or r.shape[1:] != shape_hw:
        raise ConfigError("refs", f"expected (M, {shape_hw[0]}, {shape_hw[1]}), got {r.shape}")
    idx = None
    if index is not None:
        idx = np.asarray(index)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ConfigError("index", f"expected (S,) integers, got {idx.dtype} {idx.shape}")
        idx = idx.astype(np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= r.shape[0]):
            raise ConfigError("index", f"key-frame indices must be in [0, {r.shape[0]})")
    return r, idx


def ref_chunks(refs: np.ndarray, index: np.ndarray | None, chunk: int) -> Iterator[np.ndarray]:
    """Contiguous float32 blocks of ``refs`` (``index`` rows gathered when given).

    Blocks of a contiguous float32 array are views; other dtypes and memory maps are converted
    one block at a time, so no full-size copy of the map is ever made.
    """
    count = refs.shape[0] if index is None else index.size
    for start in range(0, count, chunk):
        if index is None:
            yield np.ascontiguousarray(refs[start : start + chunk], dtype=np.float32)
        else:
            yield np.ascontiguousarray(refs[index[start : start + chunk]], dtype=np.float32)


def ncc_blocks(
    refs: np.ndarray, index: np.ndarray | None, q_rows: np.ndarray, chunk: int
) -> Iterator[tuple[slice, np.ndarray]]:
    """The products of the reference descriptors (``refs`` or ``refs[index]``, ``chunk`` at a
    time) with the query rows ``q_rows (n, h·w)``: ``(rows of the output, (block, n) float32)``.

    The query rows enter as a transposed view (BLAS takes it as it is; a contiguous copy gives
    the same products and costs a quarter of the scoring).
    """
    q_mat = q_rows.T
    pos = 0
    for block in ref_chunks(refs, index, chunk):
        n_blk = block.shape[0]
        yield slice(pos, pos + n_blk), block.reshape(n_blk, -1) @ q_mat
        pos += n_blk


def _shift_windows(desc: np.ndarray, shift_x: int, shift_y: int) -> np.ndarray:
    """All ``(2·sy+1)·(2·sx+1)`` windows of the size of the central window: ``(S, hc, wc)``."""
    height, width = desc.shape
    hc, wc = height - 2 * shift_y, width - 2 * shift_x
    views = np.lib.stride_tricks.sliding_window_view(desc, (hc, wc))  # (2sy+1, 2sx+1, hc, wc)
    return views.reshape(-1, hc, wc)


def _window_stats(desc: np.ndarray, hc: int, wc: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and L2 norm about the mean of every ``(hc, wc)`` window of ``desc (h, w)``:
    ``(mean, norm)``, each ``(h - hc + 1, w - wc + 1)`` float64, from integral images."""
    sums = []
    for c in cv2.integral2(desc, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F):
        sums.append(c[hc:, wc:] - c[:-hc, wc:] - c[hc:, :-wc] + c[:-hc, :-wc])
    mean = sums[0] / (hc * wc)
    return mean, np.sqrt(np.maximum(sums[1] - sums[0] * mean, 0.0))


class EdgeNccScorer:
    """``edge-ncc``: blurred Canny edges, zero-mean NCC, max over a small shift search."""

    name = "edge-ncc"

    def __init__(self, cfg: EdgeNccConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else EdgeNccConfig()

    @property
    def shape_hw(self) -> tuple[int, int]:
        """Descriptor shape ``(h, w)``."""
        return self.cfg.size_wh_px[1], self.cfg.size_wh_px[0]

    def describe(self, image: np.ndarray) -> np.ndarray:
        """Frame → ``(h, w)`` float32 blurred edge density, central window zero-mean unit-norm."""
        c = self.cfg
        width, height = c.size_wh_px
        gray = to_gray(image)
        # Canny at edge_scale × the descriptor size, but never above the native size: edges of
        # an upsampled image are edges of the interpolation (Nordland is 64×32 natively).
        work_w = min(width * c.edge_scale, max(gray.shape[1], width))
        work_h = min(height * c.edge_scale, max(gray.shape[0], height))
        work = resize(gray, (work_w, work_h))
        low, high = auto_canny_thresholds(work, c.canny_quantile)
        edges = cv2.Canny(work, low, high)
        blurred = smooth(edges, c.blur_sigma_px * work_w / width) / 255.0
        desc = resize(blurred, c.size_wh_px).astype(np.float64)
        sy, sx = c.shift_y_px, c.shift_x_px
        centre = desc[sy : height - sy, sx : width - sx]
        mean = centre.mean()
        norm = np.sqrt(np.sum((centre - mean) ** 2))
        if norm < 1e-9:
            return np.zeros((height, width), np.float32)
        return ((desc - mean) / norm).astype(np.float32)

    def score(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """NCC of ``query (h, w)`` with each of ``refs (M, h, w)`` (or ``refs[index]``).

        Returns ``(M,)`` (or ``(S,)``) float32 in [-1, 1], the best over all shifts.
        """
        return self.score_matrix(self.query_matrix(query), refs, index)

    def score_matrix(
        self, q_rows: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`score` from the :meth:`query_matrix` ``q_rows (S, h·w)``."""
        k = self.score_shifts_matrix(q_rows, refs, index)
        return k.reshape(k.shape[0], k.shape[1] * k.shape[2]).max(axis=1, initial=-np.inf)

    def score_shifts(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """NCC at every offset: ``(M or S, 2·shift_y_px + 1, 2·shift_x_px + 1)`` float32.

        Entry ``[m, shift_y_px + dy, shift_x_px + dx]`` compares the reference's central window
        with the query window moved by ``(dx, dy)``: it peaks where the query shows the
        reference's content moved ``dx`` pixels right and ``dy`` down.
        """
        return self.score_shifts_matrix(self.query_matrix(query), refs, index)

    def query_matrix(self, query: np.ndarray) -> np.ndarray:
        """The query side of the scoring: ``(S, h·w)`` float32, row s the query window at
        shift s, zero-mean and unit-norm (normalised in float64), zero-padded to full size.

        Zero-padding lets the (unnormalised) reference rows enter the product as they are:
        their central windows are zero-mean, unit-norm already.
        """
        return self.query_rows([(query, None)])

    def query_rows(self, blocks: Sequence[tuple[np.ndarray, np.ndarray | None]]) -> np.ndarray:
        """Query rows of several descriptors, stacked: for each ``(desc (h, w), shifts)`` the
        rows of :meth:`query_matrix` of ``desc`` at ``shifts`` (indices into its rows, in that
        order; None = all): ``(Σ shifts, h·w)`` float32."""
        c = self.cfg
        height, width = self.shape_hw
        sy, sx = c.shift_y_px, c.shift_x_px
        rows = self.window_rows(blocks)
        padded = np.zeros((rows.shape[0], height, width), np.float32)
        padded[:, sy : height - sy, sx : width - sx] = rows.reshape(
            rows.shape[0], height - 2 * sy, width - 2 * sx
        )
        return padded.reshape(rows.shape[0], height * width)

    def window_rows(self, blocks: Sequence[tuple[np.ndarray, np.ndarray | None]]) -> np.ndarray:
        """:meth:`query_rows` without the zero padding: the rows' central windows,
        ``(Σ shifts, hc·wc)`` float32, to be multiplied with the references'
        :meth:`central_windows` (the same products, without a quarter of zeros)."""
        c = self.cfg
        height, width = self.shape_hw
        hc, wc = height - 2 * c.shift_y_px, width - 2 * c.shift_x_px
        n_x = 2 * c.shift_x_px + 1
        n_all = (2 * c.shift_y_px + 1) * n_x
        chosen = [
            np.arange(n_all) if shifts is None else np.asarray(shifts) for _, shifts in blocks
        ]
        out = np.empty((sum(k.size for k in chosen), hc, wc), np.float32)
        pos = 0
        stats: dict[int, tuple[np.ndarray, ...]] = {}  # per descriptor (one may come twice)
        for (desc, _), shifts in zip(blocks, chosen, strict=True):
            if id(desc) not in stats:
                q = check_query(desc, self.shape_hw)
                windows = np.lib.stride_tricks.sliding_window_view(q, (hc, wc))
                stats[id(desc)] = (windows, *_window_stats(q, hc, wc))
            windows, mean, norm = stats[id(desc)]
            iy, ix = np.divmod(shifts, n_x)
            rows = out[pos : pos + shifts.size]
            rows[...] = windows[iy, ix]
            # zero mean, unit norm (flat windows to 0)
            n = norm[iy, ix]
            inv = np.where(n < 1e-9, 0.0, 1.0 / np.maximum(n, 1e-9))
            rows -= mean[iy, ix].astype(np.float32)[:, None, None]
            rows *= inv.astype(np.float32)[:, None, None]
            pos += shifts.size
        return out.reshape(out.shape[0], hc * wc)

    def central_windows(self, refs: np.ndarray) -> np.ndarray:
        """``(M, hc, wc)`` float32 contiguous central windows of ``refs (M, h, w)``: all of a
        reference that meets a query row."""
        sy, sx = self.cfg.shift_y_px, self.cfg.shift_x_px
        height, width = self.shape_hw
        return np.ascontiguousarray(refs[:, sy : height - sy, sx : width - sx], dtype=np.float32)

    def score_shifts_matrix(
        self, q_rows: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`score_shifts` from the :meth:`query_matrix` ``q_rows (S, h·w)``."""
        c = self.cfg
        height, width = self.shape_hw
        sy, sx = c.shift_y_px, c.shift_x_px
        n_shift = (2 * sy + 1) * (2 * sx + 1)
        if q_rows.shape != (n_shift, height * width):
            raise ConfigError("query", f"expected a ({n_shift}, {height * width}) query matrix")
        r, idx = check_ref_stack(refs, index, self.shape_hw)
        out = np.empty((r.shape[0] if idx is None else idx.size, n_shift), np.float32)
        for rows, products in ncc_blocks(r, idx, q_rows, c.chunk_refs):
            out[rows] = products
        np.clip(out, -1.0, 1.0, out=out)  # float32 rounding can overshoot ±1 by ~1e-6
        return out.reshape(-1, 2 * sy + 1, 2 * sx + 1)


class PatchSadScorer:
    """``patch-sad``: patch-normalised low-res grey, mean |difference|, min over shifts."""

    name = "patch-sad"

    def __init__(self, cfg: PatchSadConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else PatchSadConfig()
        # The quantised central windows of the last map scored: (refs object, (M, n) uint8).
        # A map's descriptors never change, so scoring frame after frame against the same
        # array quantises it once (a quarter of its float32 size), not once per frame.
        self._centres: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def shape_hw(self) -> tuple[int, int]:
        """Descriptor shape ``(h, w)``."""
        return self.cfg.size_wh_px[1], self.cfg.size_wh_px[0]

    def _ref_centres(self, refs: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``(M, n)`` uint8 quantised central windows of every ref (cached per refs object)."""
        if self._centres is not None and self._centres[0] is refs:
            return self._centres[1]
        c = self.cfg
        height, width = self.shape_hw
        sy, sx = c.shift_y_px, c.shift_x_px
        n_pix = (height - 2 * sy) * (width - 2 * sx)
        out = np.empty((r.shape[0], n_pix), np.uint8)
        pos = 0
        for block in ref_chunks(r, None, c.chunk_refs):
            n_blk = block.shape[0]
            levels = _quantise(block.reshape(n_blk, -1)).reshape(n_blk, height, width)
            out[pos : pos + n_blk] = levels[:, sy : height - sy, sx : width - sx].reshape(
                n_blk, n_pix
            )
            pos += n_blk
        self._centres = (refs, out)
        return out

    def describe(self, image: np.ndarray) -> np.ndarray:
        """Frame → ``(h, w)`` float32 patch-normalised low-resolution grey image."""
        small = resize(to_gray(image), self.cfg.size_wh_px)
        return patch_normalise(small, self.cfg.patch_px)

    def score(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """``1 - MAD / (2/√π)`` of ``query (h, w)`` with each of ``refs (M, h, w)``.

        Returns ``(M,)`` (or ``(S,)``) float32 ≤ 1, the best over all shifts.
        """
        k = self.score_shifts(query, refs, index)
        return k.reshape(k.shape[0], k.shape[1] * k.shape[2]).max(axis=1, initial=-np.inf)

    def score_shifts(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """K at every offset: ``(M or S, 2·shift_y_px + 1, 2·shift_x_px + 1)`` float32.

        Same offset convention as :meth:`EdgeNccScorer.score_shifts`.
        """
        c = self.cfg
        height, width = self.shape_hw
        q, r, idx = check_refs(query, refs, index, self.shape_hw)
        sy, sx = c.shift_y_px, c.shift_x_px
        n_pix = (height - 2 * sy) * (width - 2 * sx)
        windows = _quantise(_shift_windows(q, sx, sy).reshape(-1, n_pix))  # (S, n) uint8
        n_shift = windows.shape[0]
        sad = np.empty((r.shape[0] if idx is None else idx.size, n_shift), np.int32)
        centres = self._ref_centres(refs, r)
        rows = centres if idx is None else centres[idx]
        n_rows = rows.shape[0]
        tiled = np.empty((n_shift, min(c.chunk_refs, max(n_rows, 1)), n_pix), np.uint8)
        tiled[...] = windows[:, None, :]  # each query window repeated once per chunk row
        for pos in range(0, n_rows, c.chunk_refs):
            centre = rows[pos : pos + c.chunk_refs]
            n_blk = centre.shape[0]
            for s in range(n_shift):  # a dozen shifts; each is one SIMD pass over the chunk
                diff = cv2.absdiff(centre, tiled[s, :n_blk])
                row_sums = cv2.reduce(diff, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)  # (C, 1)
                sad[pos : pos + n_blk, s] = row_sums[:, 0]
        mad = sad.astype(np.float64) / (_SAD_LEVELS_PER_STD * n_pix)
        k = (1.0 - mad / _EXPECTED_ABS_DIFF).astype(np.float32)
        return k.reshape(-1, 2 * sy + 1, 2 * sx + 1)


def _quantise(z: np.ndarray) -> np.ndarray:
    """``(R, n)`` patch-normalised values → uint8 at 1/16 std per level, 128 = 0.

    One saturating, rounding pass: ``cv2.addWeighted`` computes ``z·16 + 0·z + 128``.
    """
    z = np.ascontiguousarray(z, dtype=np.float32)
    return cv2.addWeighted(z, _SAD_LEVELS_PER_STD, z, 0.0, 128.0, dtype=cv2.CV_8U)
