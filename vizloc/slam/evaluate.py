"""Accuracy of a SLAM run: trajectory error after rigid alignment, map agreement.

ATE (Sturm et al., "A benchmark for the evaluation of RGB-D SLAM systems", IROS 2012): the
rigid 2-D transform ``(R, t)`` minimising ``Σ_k |R p_k + t − g_k|²`` over matched positions
(Umeyama 1991 / Horn 1987 without scale)::

    μ_p, μ_g = means;  H = Σ (p_k − μ_p)(g_k − μ_g)ᵀ = U S Vᵀ
    R = V diag(1, det(V Uᵀ)) Uᵀ,  t = μ_g − R μ_p
    ATE_RMSE = sqrt(mean_k |R p_k + t − g_k|²)

Map agreement: each cell known in the reference grid (``units ≠ 0``) is mapped into the
estimate's frame by the inverse alignment and looked up (nearest cell). Over the cells known in
both, the agreement is the fraction where both say occupied (``> 0``) or both free (``< 0``).
Because free cells dominate, the recall of reference-occupied cells (an occupied estimate cell
within ``tolerance_cells``) is reported too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.run.metrics import align_rigid_2d
from vizloc.slam.grid import OccupancyGrid


@dataclass(frozen=True)
class Alignment:
    """``g ≈ R p + t``: ``rotation`` ``(2, 2)``, ``translation`` ``(2,)``, ``yaw_rad`` of R."""

    rotation: np.ndarray
    translation: np.ndarray
    yaw_rad: float

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Map points ``(..., 2)`` of the estimate frame into the reference frame."""
        return np.asarray(xy) @ self.rotation.T + self.translation

    def invert(self, xy: np.ndarray) -> np.ndarray:
        """Map reference-frame points ``(..., 2)`` into the estimate frame."""
        return (np.asarray(xy) - self.translation) @ self.rotation


def align_rigid(est_xy: np.ndarray, ref_xy: np.ndarray) -> Alignment:
    """Least-squares rigid alignment of ``est_xy`` ``(K, 2)`` onto ``ref_xy`` ``(K, 2)``."""
    p = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    g = np.asarray(ref_xy, dtype=np.float64).reshape(-1, 2)
    if p.shape != g.shape or p.shape[0] == 0:
        raise ValueError(f"need matching non-empty (K, 2) arrays, got {p.shape} and {g.shape}")
    r, t = align_rigid_2d(p, g)
    return Alignment(r, t, float(np.arctan2(r[1, 0], r[0, 0])))


def ate_rmse(est_xy: np.ndarray, ref_xy: np.ndarray) -> tuple[float, Alignment]:
    """ATE RMSE in metres after :func:`align_rigid`, and the alignment used."""
    al = align_rigid(est_xy, ref_xy)
    res = al.apply(np.asarray(est_xy, dtype=np.float64)) - np.asarray(ref_xy, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(res * res, axis=1)))), al


@dataclass(frozen=True)
class MapAgreement:
    """``agreement``: fraction of cells known in both that agree; ``known_both``: their count;
    ``coverage``: fraction of reference-known cells known in the estimate; ``occupied_recall``:
    fraction of reference-occupied cells with an estimate-occupied cell within the tolerance."""

    agreement: float
    known_both: int
    coverage: float
    occupied_recall: float


def map_agreement(
    est: OccupancyGrid, ref: OccupancyGrid, alignment: Alignment, tolerance_cells: int = 1
) -> MapAgreement:
    """Compare grid ``est`` (estimate frame) with ``ref`` (reference frame), see module doc."""
    rows, cols = np.nonzero(ref.units != 0)
    if rows.size == 0:
        return MapAgreement(0.0, 0, 0.0, 0.0)
    centres = ref.center_of(cols, rows)
    in_est = alignment.invert(centres)
    cells = est.cell_of(in_est)
    h, w = est.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
    e = np.zeros(rows.size, dtype=np.int32)
    e[inside] = est.units[cells[inside, 1], cells[inside, 0]]
    r = ref.units[rows, cols].astype(np.int32)
    both = e != 0
    agree = np.sign(e[both]) == np.sign(r[both])
    occ_est: np.ndarray = (est.units > 0).astype(np.uint8)
    if tolerance_cells > 0:
        k = 2 * tolerance_cells + 1
        occ_est = np.asarray(cv2.dilate(occ_est, np.ones((k, k), np.uint8)))
    ref_occ = r > 0
    hit = np.zeros(rows.size, dtype=bool)
    sel = inside & ref_occ
    hit[sel] = occ_est[cells[sel, 1], cells[sel, 0]] > 0
    n_occ = int(ref_occ.sum())
    return MapAgreement(
        agreement=float(agree.mean()) if both.any() else 0.0,
        known_both=int(both.sum()),
        coverage=float(both.mean()),
        occupied_recall=float(hit[ref_occ].sum() / n_occ) if n_occ else 0.0,
    )
