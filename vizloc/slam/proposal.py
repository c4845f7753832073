"""The scan-matched proposal of PF-SLAM: sample each particle from prior × scan likelihood.

For particle ``i`` with noise-free prediction ``m_i = x_i ⊕ u`` the correlation window
``(dyaw, dy, dx)`` around ``m_i`` is a discrete pose set ``s``; over it::

    log q_i(s) = β · C_i(s) / 255 − ½ (|Δxy(s)|² / σ_xy² + Δyaw(s)² / σ_yaw²)

with ``C_i`` the scan correlation (:func:`vizloc.slam.scan_match.correlate`) and ``σ_xy``,
``σ_yaw`` the odometry noise of this increment (:func:`vizloc.slam.motion.noise_sigmas`). The
particle's new pose is **drawn** from the Gaussian of ``q_i``'s mean and covariance (continuous;
or, with ``gaussian=False``, from ``q_i``'s cells themselves), and its log weight grows by the
log evidence ``log Σ_s exp(log q_i(s))``: the scan likelihood averaged over where odometry
puts the robot, rather than its maximum (the prior's normaliser is the same for every particle
and cancels). Real odometry can be off by more than the fine window (Intel raw: up to 0.12 rad
in one scan), so the window is first centred on the arg-max of the same product over a coarse,
wider window (:func:`coarse_centres`); the prior stays centred on the prediction. Both
windows read one distance transform of the map.

This is the "improved proposal" of G. Grisetti, C. Stachniss, W. Burgard, *Improved Techniques
for Grid Mapping with Rao-Blackwellized Particle Filters*, IEEE T-RO 23(1), 2007 (§IV), on the
window's grid instead of a Gaussian fit. Where a scan pins the pose, every particle lands on
the same peak; where it cannot (the length of a corridor, unmapped space ahead), the odometry
prior spreads them and no particle gains weight from a lucky shift, so a single step cannot
pull the estimate onto an aliased pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vizloc.slam.grid import OccupancyGrid
from vizloc.slam.motion import MotionNoise, noise_sigmas
from vizloc.slam.scan_match import (
    LikelihoodField,
    MatchConfig,
    MatchResult,
    apply_shift,
    correlate,
    field_of,
    window_distance,
)


@dataclass(frozen=True)
class Proposal:
    """``shift`` ``(N, 3)`` drawn per particle (world frame, from its window's centre),
    ``log_evidence`` ``(N,)``, ``score`` ``(N,)`` the correlation at the drawn shift; ``poses``
    ``(N, 3)`` the drawn poses (filled by :func:`propose`)."""

    shift: np.ndarray
    log_evidence: np.ndarray
    score: np.ndarray
    poses: np.ndarray | None = None


def propose(
    means: np.ndarray,
    points: np.ndarray,
    grid: OccupancyGrid,
    increment: np.ndarray,
    noise: MotionNoise,
    match: MatchConfig,
    coarse: MatchConfig | None,
    beta: float,
    rng: np.random.Generator,
    gaussian: bool = False,
) -> Proposal:
    """Draw every particle from its prediction ``means`` ``(N, 3)`` (see the module docstring);
    ``coarse`` (or None) is the centring window."""
    dist, corner = window_distance(grid, means, points, match, coarse)
    centres = means
    if coarse is not None:
        lf = field_of(dist, corner, grid, coarse.sigma_m)
        centres = coarse_centres(means, points, lf, increment, noise, coarse, beta)
    res = correlate(centres, points, field_of(dist, corner, grid, match.sigma_m), match)
    off = centres - means
    off[:, 2] = (off[:, 2] + np.pi) % (2 * np.pi) - np.pi
    nll = prior_nll(off, increment, noise, match, grid.cell_m)
    prop = draw(res, nll, beta, match, grid.cell_m, rng, gaussian)
    return Proposal(prop.shift, prop.log_evidence, prop.score, apply_shift(centres, prop.shift))


def coarse_centres(
    means: np.ndarray,
    points: np.ndarray,
    lf: LikelihoodField,
    increment: np.ndarray,
    noise: MotionNoise,
    coarse: MatchConfig,
    beta: float,
) -> np.ndarray:
    """Each prediction ``(N, 3)`` moved to the arg-max of ``β·C/255 − prior`` over the coarse
    window (its smoother field ``lf``, every ``beam_stride``-th beam, the correlation scaled
    back to all beams)."""
    res = correlate(means, points[:: coarse.beam_stride], lf, coarse)
    nll = prior_nll(np.zeros_like(means), increment, noise, coarse, lf.cell_m)
    n = means.shape[0]
    obj = (beta * coarse.beam_stride / 255.0) * res.scores.reshape(n, -1) - nll.reshape(n, -1)
    best = np.argmax(obj, axis=1)
    s = coarse.xy_offsets_cells().size
    k, j, i = np.unravel_index(best, (coarse.shifts_yaw, s, s))
    xy = coarse.xy_offsets_cells() * lf.cell_m
    shift = np.stack([xy[i], xy[j], coarse.yaw_offsets_rad()[k]], axis=-1)
    return apply_shift(means, shift)


def prior_nll(
    offsets: np.ndarray,
    increment: np.ndarray,
    noise: MotionNoise,
    match: MatchConfig,
    cell_m: float,
) -> np.ndarray:
    """``(N, Y, S, S)`` negative log prior (axes yaw, dy, dx) of every window shift of each
    particle, whose window is centred ``offsets`` ``(N, 3)`` (world dx, dy, dyaw) away from its
    noise-free prediction."""
    s_xy, s_yaw = noise_sigmas(increment, noise)
    off = np.asarray(offsets, dtype=np.float64)
    dxy = match.xy_offsets_cells() * cell_m
    dyaw = match.yaw_offsets_rad()
    tx = (off[:, 0, None] + dxy[None, :]) / max(s_xy, 1e-9)  # (N, S) over dx
    ty = (off[:, 1, None] + dxy[None, :]) / max(s_xy, 1e-9)  # (N, S) over dy
    ta = (off[:, 2, None] + dyaw[None, :]) / max(s_yaw, 1e-9)  # (N, Y)
    return 0.5 * (
        (ta * ta)[:, :, None, None] + (ty * ty)[:, None, :, None] + (tx * tx)[:, None, None, :]
    )


def draw(
    res: MatchResult,
    nll: np.ndarray,
    beta: float,
    match: MatchConfig,
    cell_m: float,
    rng: np.random.Generator,
    gaussian: bool = False,
) -> Proposal:
    """Sample one shift per particle from ``q_i`` (see the module docstring); one uniform draw
    per particle from ``rng``. With ``gaussian``, from the Gaussian of ``q_i``'s mean and
    covariance instead (plus each window step's own uniform spread), as Grisetti et al. do:
    continuous poses, one ``(N, 3)`` normal draw."""
    n = res.scores.shape[0]
    flat = res.scores.reshape(n, -1)
    logq = (beta / 255.0) * flat - nll.reshape(n, -1)
    top = logq.max(axis=1, keepdims=True)
    q = np.exp(logq - top)
    total = q.sum(axis=1)
    log_evidence = top[:, 0] + np.log(total)
    if gaussian:
        return _draw_gaussian(q / total[:, None], flat, log_evidence, match, cell_m, rng)
    s = match.xy_offsets_cells().size
    cdf = np.cumsum(q, axis=1)
    u = rng.random(n) * total
    pick = np.minimum((cdf < u[:, None]).sum(axis=1), flat.shape[1] - 1)
    k, j, i = np.unravel_index(pick, (match.shifts_yaw, s, s))
    xy = match.xy_offsets_cells() * cell_m
    shift = np.stack([xy[i], xy[j], match.yaw_offsets_rad()[k]], axis=-1)
    score = flat[np.arange(n), pick].astype(np.float64)
    return Proposal(shift=shift, log_evidence=log_evidence, score=score)


def _draw_gaussian(
    q: np.ndarray,
    flat: np.ndarray,
    log_evidence: np.ndarray,
    match: MatchConfig,
    cell_m: float,
    rng: np.random.Generator,
) -> Proposal:
    """Shifts ``~ N(μ_i, Σ_i)`` of the normalised window weights ``q`` ``(N, K)``."""
    n = q.shape[0]
    xy = match.xy_offsets_cells() * cell_m
    yaw = match.yaw_offsets_rad()
    kk, jj, ii = np.meshgrid(yaw, xy, xy, indexing="ij")
    offs = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], axis=-1)  # (K, 3)
    mu = q @ offs
    d = offs[None, :, :] - mu[:, None, :]
    cov = np.einsum("nk,nki,nkj->nij", q, d, d)
    step = np.array(
        [match.step_xy_cells * cell_m, match.step_xy_cells * cell_m, match.step_yaw_rad]
    )
    cov += np.diag(step**2 / 12.0)[None]
    chol = np.linalg.cholesky(cov)
    shift = mu + np.einsum("nij,nj->ni", chol, rng.standard_normal((n, 3)))
    score = flat[np.arange(n), np.argmax(q, axis=1)].astype(np.float64)
    return Proposal(shift=shift, log_evidence=log_evidence, score=score)
