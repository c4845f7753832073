"""The scan-matched proposal of PF-SLAM: sample each particle from prior × scan likelihood.

For particle ``i`` with noise-free prediction ``m_i = x_i ⊕ u`` the correlation window
``(dyaw, dy, dx)`` around ``m_i`` is a discrete pose set ``s``; over it::

    log q_i(s) = β · C_i(s) / 255 − ½ (|Δxy(s)|² / σ_xy² + Δyaw(s)² / σ_yaw²)

with ``C_i`` the scan correlation (:func:`vizloc.slam.scan_match.correlate`) and ``σ_xy``,
``σ_yaw`` the odometry noise of this increment (:func:`vizloc.slam.motion.noise_sigmas`). The
particle's new pose is **drawn** from ``q_i`` (normalised), and its log weight grows by the
log evidence ``log Σ_s exp(log q_i(s))``: the scan likelihood averaged over where odometry
puts the robot, rather than its maximum (the prior's normaliser is the same for every particle
and cancels). Real odometry can be off by more than the fine window (Intel raw: up to 0.12 rad
in one scan), so the window is first centred on the arg-max of the same product over a coarse,
wider window (:func:`vizloc.slam.pf_slam.coarse_centres`); the prior stays centred on the
prediction.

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

from vizloc.slam.motion import MotionNoise, noise_sigmas
from vizloc.slam.scan_match import MatchConfig, MatchResult


@dataclass(frozen=True)
class Proposal:
    """``shift`` ``(N, 3)`` drawn per particle (world frame), ``log_evidence`` ``(N,)``,
    ``score`` ``(N,)`` the correlation at the drawn shift."""

    shift: np.ndarray
    log_evidence: np.ndarray
    score: np.ndarray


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
) -> Proposal:
    """Sample one shift per particle from ``q_i`` (see the module docstring); one uniform draw
    per particle from ``rng``."""
    n = res.scores.shape[0]
    flat = res.scores.reshape(n, -1)
    logq = (beta / 255.0) * flat - nll.reshape(n, -1)
    top = logq.max(axis=1, keepdims=True)
    q = np.exp(logq - top)
    total = q.sum(axis=1)
    log_evidence = top[:, 0] + np.log(total)
    cdf = np.cumsum(q, axis=1)
    u = rng.random(n) * total
    pick = np.minimum((cdf < u[:, None]).sum(axis=1), flat.shape[1] - 1)
    s = match.xy_offsets_cells().size
    k, j, i = np.unravel_index(pick, (match.shifts_yaw, s, s))
    xy = match.xy_offsets_cells() * cell_m
    shift = np.stack([xy[i], xy[j], match.yaw_offsets_rad()[k]], axis=-1)
    score = flat[np.arange(n), pick].astype(np.float64)
    return Proposal(shift=shift, log_evidence=log_evidence, score=score)
