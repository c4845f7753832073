"""The default scorer, ``combined``: HOG and local-contrast NCC, one weighted K.

Two descriptors of one frame, each scored with a zero-mean normalised correlation maximised
over a small shift search (as in :mod:`vizloc.route.scorers`), and summed with fixed weights::

    K = w_hog · K_hog + w_lcn · K_lcn,   w ∝ (2, 1) / std(K_part) = (0.51, 0.49)

(the stds of each part's K over the key frames, medians over the real pairs: 0.087 and 0.045),
so HOG carries two thirds of the contrast. Being a fixed linear combination per key frame,
subset and full scoring agree.

``hog`` — histograms of oriented gradients (Dalal & Triggs, CVPR 2005) on the grey frame
resized to ``size_wh_px`` (128×64): central-difference gradients, ``bins`` unsigned
orientations over [0, π) weighted by magnitude, summed over ``cell_px`` cells, each cell divided
by the RMS cell energy of its 3×3 neighbourhood, clipped at 0.5 and square-rooted. The score
is the NCC of the cell grids, the query moved by up to ``shift_cells`` cells sideways (±12 %
of the width: lateral offsets, a cropped or shifted camera). Gradient orientation survives what
changes brightness (night, exposure, gamma, snow's contrast) and the cells tolerate a few
pixels of misalignment.

``lcn`` — local contrast normalisation: the grey frame at 64×32, minus its Gaussian local mean
(σ = ``sigma_px``), over its local standard deviation (+ 2 grey levels, so flat regions do
not amplify noise); NCC with the edge-ncc shift search (±6 × ±1 px).

The scale search (``zoom``, 1.055): another camera's field of view (a crop, another lens)
shows the scene enlarged or shrunk, which the 64×32 grid's shift search does not cover. The
descriptor also carries LCN of the zoomed view (:func:`zoomed`: the central 1/1.055 of the
HOG-sized grey image enlarged back), and K_lcn is the best of the query's LCN and its zoomed
view against the key frame's LCN, and of the query's LCN against the key frame's zoomed view:
symmetric, so a query camera 5–10 % narrower or wider than the map's is covered alike. The
zoomed comparisons search every 2nd sideways shift (``zoom_step_px``; 2.1× the LCN product
of no search). A larger step confuses a zoom with a step along the route: 1.11 both ways
lost 4 points on Gardens Point day_right → day_left (95 → 91 %).

Measured (argmax K after subtracting each key frame's mean, within tolerance; Gardens Point
day_left → day_right, day_right → night_right, day_left → night_right ±2, Nordland summer →
winter every 4th query frame against the whole route ±1)::

    patch-sad              74 %  18 %   8 %  12 %
    edge-ncc               60 %  42 %  16 %  15 %
    hog                    77 %  76 %  53 %  46 %
    lcn                    68 %  56 %  24 %  34 %
    hog + lcn (combined)   82 %  79 %  50 %  55 %
    hog + lcn + edge-ncc   84 %  82 %  52 %  52 %   (3× the describe cost: Canny)

The descriptor is the two parts flattened and concatenated: shape ``(1, D)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vizloc.errors import ConfigError
from vizloc.route.preprocess import resize, to_gray
from vizloc.route.scorers import (
    EdgeNccConfig,
    EdgeNccScorer,
    Scorer,
    check_query,
    check_ref_stack,
    ncc_blocks,
    ref_chunks,
)

_ORIENT_BINS_MAX = 36


@dataclass(frozen=True)
class HogConfig:
    """size_wh_px: working image (width, height); cell_px: cell side; bins: orientations;
    shift_cells: ± sideways search in cells; clip: cell values clipped here before the root."""

    size_wh_px: tuple[int, int] = (128, 64)
    cell_px: int = 8
    bins: int = 9
    shift_cells: int = 2
    clip: float = 0.5

    def __post_init__(self) -> None:
        width, height = self.size_wh_px
        if self.cell_px < 2 or width % self.cell_px or height % self.cell_px:
            raise ConfigError("cell_px", f"must be >= 2 and divide {self.size_wh_px}")
        if not 2 <= self.bins <= _ORIENT_BINS_MAX:
            raise ConfigError("bins", f"must be in [2, {_ORIENT_BINS_MAX}], got {self.bins}")
        cells_x = width // self.cell_px
        if not 0 <= 2 * self.shift_cells <= cells_x - 2:
            raise ConfigError("shift_cells", f"must be in [0, {(cells_x - 2) // 2}]")
        if not self.clip > 0:
            raise ConfigError("clip", f"must be > 0, got {self.clip}")


@dataclass(frozen=True)
class LcnConfig:
    """The local-contrast NCC: its descriptor and shift search, and the local window σ."""

    ncc: EdgeNccConfig = field(
        default_factory=lambda: EdgeNccConfig(size_wh_px=(64, 32), shift_x_px=6, shift_y_px=1)
    )
    sigma_px: float = 2.0

    def __post_init__(self) -> None:
        if not self.sigma_px > 0:
            raise ConfigError("sigma_px", f"must be > 0, got {self.sigma_px}")


@dataclass(frozen=True)
class CombinedConfig:
    """The parts of ``combined`` and their weights (HOG, LCN; normalised to sum 1);
    ``zoom``: the scale of LCN's zoomed view (the scale search; None: none)."""

    hog: HogConfig = field(default_factory=HogConfig)
    lcn: LcnConfig = field(default_factory=LcnConfig)
    weights: tuple[float, float] = (0.51, 0.49)
    zoom: float | None = 1.055
    zoom_step_px: int = 2  # the zoomed comparisons' sideways shifts: every n-th of LCN's

    def __post_init__(self) -> None:
        if len(self.weights) != 2 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ConfigError("weights", f"need 2 weights >= 0 with a positive sum: {self.weights}")
        if self.zoom is not None and not 1.0 < self.zoom <= 1.5:
            raise ConfigError("zoom", f"must be in (1, 1.5] or None, got {self.zoom}")
        if not 1 <= self.zoom_step_px <= 4:
            raise ConfigError("zoom_step_px", f"must be in [1, 4], got {self.zoom_step_px}")


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows of ``x (R, n)`` to zero mean and unit L2 norm (flat rows to 0), float32."""
    x = x.astype(np.float32)
    x = x - x.mean(axis=1, keepdims=True)
    norm = np.sqrt(np.sum(x * x, axis=1, keepdims=True))
    return np.where(norm < 1e-9, 0.0, x / np.maximum(norm, 1e-9)).astype(np.float32)


class HogScorer:
    """HOG cells, NCC maximised over sideways shifts of whole cells."""

    name = "hog"

    def __init__(self, cfg: HogConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else HogConfig()
        # The normalised central windows of the last map scored (a map never changes).
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def shape_hw(self) -> tuple[int, int]:
        """``(cells_y, cells_x · bins)``."""
        c = self.cfg
        return c.size_wh_px[1] // c.cell_px, (c.size_wh_px[0] // c.cell_px) * c.bins

    def describe(self, image: np.ndarray) -> np.ndarray:
        """Frame → ``(cells_y, cells_x · bins)`` float32 normalised cell histograms."""
        c = self.cfg
        gray = resize(to_gray(image), c.size_wh_px).astype(np.float32)
        kernel = np.array([[-1.0, 0.0, 1.0]], np.float32)
        gx = cv2.filter2D(gray, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.filter2D(gray, cv2.CV_32F, kernel.T, borderType=cv2.BORDER_REPLICATE)
        mag, angle = cv2.cartToPolar(gx, gy)  # angle in [0, 2π)
        b = (np.mod(angle, np.pi) * (c.bins / np.pi)).astype(np.int64)
        np.minimum(b, c.bins - 1, out=b)
        height, width = gray.shape
        cy, cx = height // c.cell_px, width // c.cell_px
        # histogram of (cell, bin) pairs weighted by magnitude: (cy, cx, bins)
        rows = np.arange(height) // c.cell_px
        cols = np.arange(width) // c.cell_px
        cell = (rows[:, None] * cx + cols[None, :]) * c.bins
        hist = np.bincount(
            (cell + b).ravel(), weights=mag.ravel(), minlength=cy * cx * c.bins
        ).reshape(cy, cx, c.bins)
        energy = np.ascontiguousarray((hist * hist).sum(axis=2))
        local = cv2.blur(energy, (3, 3), borderType=cv2.BORDER_REFLECT)
        hist = hist / np.sqrt(local[..., None] * c.bins + 1e-3)
        hist = np.sqrt(np.minimum(hist, c.clip))
        return hist.reshape(cy, cx * c.bins).astype(np.float32)

    def _centres(self, refs: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``(M, n)`` unit-norm central cell columns of every ref (cached per refs object)."""
        if self._cache is not None and self._cache[0] is refs:
            return self._cache[1]
        c = self.cfg
        cy, width = self.shape_hw
        cx, s = width // c.bins, c.shift_cells
        out = np.empty((r.shape[0], cy * (cx - 2 * s) * c.bins), np.float32)
        pos = 0
        for block in ref_chunks(r, None, 4096):
            n_blk = block.shape[0]
            centre = block.reshape(n_blk, cy, cx, c.bins)[:, :, s : cx - s, :]
            out[pos : pos + n_blk] = _unit_rows(centre.reshape(n_blk, -1))
            pos += n_blk
        self._cache = (refs, out)
        return out

    def score(
        self, query: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """NCC of the central cell columns of each ref with the query's shifted ones: ``(M,)``."""
        return self.score_matrix(self.query_matrix(query), refs, index)

    def query_matrix(self, query: np.ndarray) -> np.ndarray:
        """The query side of the scoring: ``(n, S)`` float32, column s the query's central
        cell columns moved by shift s, zero-mean and unit-norm."""
        c = self.cfg
        q = check_query(query, self.shape_hw)
        cy, width = self.shape_hw
        cx, s = width // c.bins, c.shift_cells
        q3 = q.reshape(cy, cx, c.bins)
        shifts = [q3[:, s + d : cx - s + d, :].reshape(1, -1) for d in range(-s, s + 1)]
        return np.ascontiguousarray(_unit_rows(np.concatenate(shifts, axis=0)).T)

    def score_matrix(
        self, q_mat: np.ndarray, refs: np.ndarray, index: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`score` from the :meth:`query_matrix` ``q_mat (n, S)``."""
        r, idx = check_ref_stack(refs, index, self.shape_hw)
        centres = self._centres(refs, r)
        if q_mat.shape != (centres.shape[1], 2 * self.cfg.shift_cells + 1):
            raise ConfigError(
                "query",
                f"expected a {(centres.shape[1], 2 * self.cfg.shift_cells + 1)} query matrix",
            )
        rows = centres if idx is None else centres[idx]
        return np.clip((rows @ q_mat).max(axis=1, initial=-1.0), -1.0, 1.0)


class LcnScorer(EdgeNccScorer):
    """Local-contrast-normalised grey image, zero-mean NCC over the edge-ncc shift search."""

    name = "lcn"

    def __init__(self, cfg: LcnConfig | None = None) -> None:
        self.lcn_cfg = cfg if cfg is not None else LcnConfig()
        super().__init__(self.lcn_cfg.ncc)

    def describe(self, image: np.ndarray) -> np.ndarray:
        """Frame → ``(h, w)`` float32 contrast-normalised grey, central window unit-norm."""
        c = self.cfg
        width, height = c.size_wh_px
        gray = resize(to_gray(image), (width, height)).astype(np.float32)
        sigma = self.lcn_cfg.sigma_px
        local_mean = cv2.GaussianBlur(gray, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        d = gray - local_mean
        local_var = cv2.GaussianBlur(d * d, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        desc = (d / (np.sqrt(local_var) + 2.0)).astype(np.float64)
        sy, sx = c.shift_y_px, c.shift_x_px
        centre = desc[sy : height - sy, sx : width - sx]
        norm = np.sqrt(np.sum((centre - centre.mean()) ** 2))
        if norm < 1e-9:
            return np.zeros((height, width), np.float32)
        return ((desc - centre.mean()) / norm).astype(np.float32)


def zoomed(gray: np.ndarray, zoom: float) -> np.ndarray:
    """The central ``1 / zoom`` of ``gray`` enlarged to its size (bilinear): the view of a
    camera with a narrower field of view (by ``zoom``) from the same place."""
    height, width = gray.shape[:2]  # a grey or a colour image
    m = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), 0.0, zoom)
    return cv2.warpAffine(
        gray, m, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )


def _max_ncc(
    refs: np.ndarray, index: np.ndarray | None, q_rows: np.ndarray, chunk: int
) -> np.ndarray:
    """``(M,)`` or ``(S,)``: the best NCC of each ref with the rows of ``q_rows (n, h·w)``."""
    out = np.empty(refs.shape[0] if index is None else index.size, np.float32)
    for rows, products in ncc_blocks(refs, index, q_rows, chunk):
        out[rows] = products.max(axis=1, initial=-1.0)
    return np.clip(out, -1.0, 1.0)  # float32 rounding can overshoot ±1 by ~1e-6


@dataclass(frozen=True)
class PreparedQuery:
    """A ``combined`` query descriptor with the query side of its scoring done
    (:meth:`CombinedScorer.prepare`): what :meth:`CombinedScorer.score` takes in its place."""

    descriptor: np.ndarray  # (1, D) float32
    hog: np.ndarray  # HogScorer.query_matrix of its HOG part
    # LcnScorer.window_rows of its LCN part (S, hc·wc); with the scale search, its rows
    # ordered as CombinedScorer.prepare says, after those of its zoomed view's
    lcn: np.ndarray


class CombinedScorer:
    """``combined``: the weighted sum of HOG's and LCN's K (the module docstring)."""

    name = "combined"
    describes_at_scale = True  # describe() takes a query scale
    # RouteFilterConfig.stop_max_change / stop_map_min_change are measured on this descriptor
    # (vizloc.route.stops): a standing camera holds the filter only with it
    tells_stops = True

    def __init__(self, cfg: CombinedConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else CombinedConfig()
        self._hog_lcn = (HogScorer(self.cfg.hog), LcnScorer(self.cfg.lcn))
        # the zoomed view's part is LCN's again
        zoom = () if self.cfg.zoom is None else self._hog_lcn[1:]
        self._parts: tuple[Scorer, ...] = self._hog_lcn + zoom
        self._stepped, self._others = self._stepped_rows()  # fixed by the config
        sizes = [int(np.prod(p.shape_hw)) for p in self._parts]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])
        total = float(sum(self.cfg.weights))
        self._weights = tuple(w / total for w in self.cfg.weights)
        self._views: tuple[np.ndarray, list[np.ndarray]] | None = None

    @property
    def shape_hw(self) -> tuple[int, int]:
        """``(1, D)``: the two descriptors flattened end to end."""
        return 1, int(self._offsets[-1])

    def describe(self, image: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Frame → ``(1, D)`` float32: HOG, LCN and (with the scale search) LCN of the
        :func:`zoomed` HOG-sized grey image.

        ``scale``: the frame is first scaled about its centre by this factor (HOG-sized, the
        lost border mirrored, and LCN taken from that image): a query camera's scale relative
        to the map's (``LocalizeConfig.query_scale``; 0.92 undoes an 8 % crop).
        """
        gray = to_gray(image)
        hog, lcn = self._hog_lcn
        small = resize(gray, hog.cfg.size_wh_px)  # what HOG describes
        if scale == 1.0:
            parts = [hog.describe(small), lcn.describe(gray)]
        else:
            small = zoomed(small, scale)
            parts = [hog.describe(small), lcn.describe(small)]
        if self.cfg.zoom is not None:
            parts.append(lcn.describe(zoomed(small, self.cfg.zoom)))
        return np.concatenate([p.ravel() for p in parts])[None, :]

    def _split(self, refs: np.ndarray) -> list[np.ndarray]:
        """Each part's float32 copy of ``refs`` (made once per refs object: the parts' scorers
        then read contiguous blocks and keep their own caches): HOG's ``(M, h, w)``, and of
        the LCN parts only the :meth:`~LcnScorer.central_windows` their query rows meet."""
        if self._views is not None and self._views[0] is refs:
            return self._views[1]
        views = []
        for p, a, b in zip(self._parts, self._offsets[:-1], self._offsets[1:], strict=True):
            part = refs[:, 0, a:b].reshape(refs.shape[0], *p.shape_hw)
            if isinstance(p, LcnScorer):
                views.append(p.central_windows(part))
            else:
                views.append(np.ascontiguousarray(part, dtype=np.float32))
        self._views = (refs, views)
        return views

    def prepare(self, query: np.ndarray) -> PreparedQuery:
        """The query side of :meth:`score` for ``query (1, D)``, done once per frame (where
        the frame is described, :mod:`vizloc.route.describe`); scoring the result gives the
        same K as scoring ``query``."""
        q = check_query(query, self.shape_hw)
        hog, lcn = self._hog_lcn
        (a, b), (c, d), *zoom_part = zip(self._offsets[:-1], self._offsets[1:], strict=True)
        lcn_desc = q[0, c:d].reshape(lcn.shape_hw)
        if zoom_part:
            # [zoomed view at the stepped shifts | LCN at the stepped shifts | LCN's other
            # shifts]: the key frame's LCN meets all rows, its zoomed view the middle block
            (e, f) = zoom_part[0]
            stepped, others = self._stepped, self._others
            zoom_desc = q[0, e:f].reshape(lcn.shape_hw)
            lcn_rows = lcn.window_rows(
                [(zoom_desc, stepped), (lcn_desc, stepped), (lcn_desc, others)]
            )
        else:
            lcn_rows = lcn.window_rows([(lcn_desc, None)])
        return PreparedQuery(
            descriptor=q,
            hog=hog.query_matrix(np.ascontiguousarray(q[0, a:b].reshape(hog.shape_hw))),
            lcn=lcn_rows,
        )

    def _stepped_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows of LCN's query matrix at every ``zoom_step_px``-th sideways shift, and the
        others."""
        c = self._hog_lcn[1].cfg
        n_x = 2 * c.shift_x_px + 1
        grid = np.arange((2 * c.shift_y_px + 1) * n_x).reshape(-1, n_x)
        stepped = np.zeros(grid.shape, bool)
        stepped[:, :: self.cfg.zoom_step_px] = True
        return grid[stepped], grid[~stepped]

    def score(
        self,
        query: np.ndarray | PreparedQuery,
        refs: np.ndarray,
        index: np.ndarray | None = None,
    ) -> np.ndarray:
        """Weighted K of ``query (1, D)`` (or its :meth:`prepare`) against ``refs (M, 1, D)``:
        ``(M,)`` or ``(S,)``."""
        prepared = query if isinstance(query, PreparedQuery) else self.prepare(query)
        r, idx = check_ref_stack(refs, index, self.shape_hw)
        views = self._split(refs if isinstance(refs, np.ndarray) else r)
        hog, lcn = self._hog_lcn
        w_hog, w_lcn = self._weights
        total = np.zeros(r.shape[0] if idx is None else idx.size, np.float64)
        total += w_hog * hog.score_matrix(prepared.hog, views[0], idx)
        chunk = lcn.cfg.chunk_refs
        stepped, others = self._stepped, self._others
        n_step = stepped.size
        n_rows = n_step + others.size if self.cfg.zoom is None else 2 * n_step + others.size
        if prepared.lcn.shape != (n_rows, views[1][0].size):
            raise ConfigError("query", f"expected a ({n_rows}, {views[1][0].size}) query matrix")
        k = _max_ncc(views[1], idx, prepared.lcn, chunk)
        if self.cfg.zoom is None:
            total += w_lcn * k
            return total.astype(np.float32)
        # the scale search: the best of the query's LCN and its zoomed view against the key
        # frame's LCN, and of the query's LCN against the key frame's zoomed view
        k_zoomed_ref = _max_ncc(views[2], idx, prepared.lcn[n_step : 2 * n_step], chunk)
        total += w_lcn * np.maximum(k, k_zoomed_ref)
        return total.astype(np.float32)
