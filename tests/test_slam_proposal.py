"""The scan-matched proposal (vizloc.slam.proposal) and the mode estimate of vizloc.slam.pf_slam."""

from __future__ import annotations

import numpy as np
import pytest

from vizloc.slam.motion import MotionNoise, noise_sigmas
from vizloc.slam.pf_slam import mode_estimate
from vizloc.slam.proposal import draw, prior_nll
from vizloc.slam.scan_match import MatchConfig, MatchResult

MATCH = MatchConfig(shifts_xy=5, shifts_yaw=3, step_yaw_rad=0.02)
CELL = 0.05
INC = np.array([0.5, 0.0, 0.1])
NOISE = MotionNoise()


def _result(scores: np.ndarray) -> MatchResult:
    n = scores.shape[0]
    return MatchResult(shift=np.zeros((n, 3)), score=np.zeros(n), scores=scores)


def test_prior_is_zero_at_the_prediction_and_follows_the_offset() -> None:
    s_xy, s_yaw = noise_sigmas(INC, NOISE)
    off = np.array([[0.0, 0.0, 0.0], [CELL, -2 * CELL, -0.02]])
    nll = prior_nll(off, INC, NOISE, MATCH, CELL)
    assert nll.shape == (2, 3, 5, 5)
    # particle 0: window centred on its prediction, minimum 0 in the middle
    assert nll[0, 1, 2, 2] == 0.0
    assert nll[0].argmin() == np.ravel_multi_index((1, 2, 2), (3, 5, 5))
    # particle 1: the window centre is (+1 cell, −2 cells, −0.02) off; shift (−1, +2, +0.02) undoes it
    assert nll[1, 2, 4, 1] == pytest.approx(0.0, abs=1e-12)
    want = 0.5 * ((CELL / s_xy) ** 2 + (2 * CELL / s_xy) ** 2 + (0.02 / s_yaw) ** 2)
    assert nll[1, 1, 2, 2] == pytest.approx(want)


def test_a_sharp_peak_takes_every_particle_and_the_evidence_is_the_log_sum() -> None:
    n = 50
    scores = np.zeros((n, 3, 5, 5), dtype=np.int64)
    scores[:, 0, 3, 1] = 255 * 200  # yaw −0.02, dy +1 cell, dx −1 cell
    nll = prior_nll(np.zeros((n, 3)), INC, NOISE, MATCH, CELL)
    prop = draw(_result(scores), nll, 0.5, MATCH, CELL, np.random.default_rng(0))
    assert np.allclose(prop.shift, [[-CELL, CELL, -0.02]] * n)
    assert np.all(prop.score == 255 * 200)
    logq = 0.5 * scores.reshape(n, -1) / 255.0 - nll.reshape(n, -1)
    brute = np.log(np.exp(logq - logq.max(axis=1, keepdims=True)).sum(axis=1)) + logq.max(axis=1)
    assert np.allclose(prop.log_evidence, brute)


def test_draws_follow_prior_times_likelihood() -> None:
    """With scores favouring +dx linearly, the empirical distribution of 20,000 draws matches
    the normalised q over the window (each of the 75 cells within 4 standard errors)."""
    n = 20_000
    dx = np.arange(5) - 2
    scores = np.broadcast_to((255 * 2 * (dx + 2))[None, None, None, :], (n, 3, 5, 5)).astype(
        np.int64
    )
    nll = prior_nll(np.zeros((n, 3)), INC, NOISE, MATCH, CELL)
    prop = draw(_result(scores), nll, 0.5, MATCH, CELL, np.random.default_rng(1))
    logq = 0.5 * scores[0].reshape(-1) / 255.0 - nll[0].reshape(-1)
    q = np.exp(logq - logq.max())
    q /= q.sum()
    yaw_i = np.rint(prop.shift[:, 2] / 0.02).astype(int) + 1
    dy_i = np.rint(prop.shift[:, 1] / CELL).astype(int) + 2
    dx_i = np.rint(prop.shift[:, 0] / CELL).astype(int) + 2
    counts = np.bincount(np.ravel_multi_index((yaw_i, dy_i, dx_i), (3, 5, 5)), minlength=75)
    se = np.sqrt(n * q * (1 - q)) + 1.0
    assert np.all(np.abs(counts - n * q) < 4 * se)
    # the likelihood pulls the draws to +dx
    assert prop.shift[:, 0].mean() > 0.01


def test_evidence_prefers_the_particle_whose_window_holds_the_scan() -> None:
    scores = np.zeros((2, 3, 5, 5), dtype=np.int64)
    scores[0, 1, 2, 2] = 255 * 40
    scores[1, 1, 2, 2] = 255 * 10
    nll = prior_nll(np.zeros((2, 3)), INC, NOISE, MATCH, CELL)
    prop = draw(_result(scores), nll, 0.5, MATCH, CELL, np.random.default_rng(2))
    assert prop.log_evidence[0] > prop.log_evidence[1] + 10


def test_mode_estimate_takes_the_heavier_cluster_and_averages_across_the_yaw_wrap() -> None:
    rng = np.random.default_rng(3)
    a = np.column_stack(
        [rng.normal(2.0, 0.03, 20), rng.normal(1.0, 0.03, 20), np.full(20, np.pi - 0.01)]
    )
    a[::2, 2] = -np.pi + 0.01  # the cluster straddles ±π
    b = np.column_stack([rng.normal(5.0, 0.03, 10), rng.normal(1.0, 0.03, 10), np.zeros(10)])
    particles = np.vstack([a, b])
    log_w = np.zeros(30)
    log_w[20:] = np.log(1.5)  # b is 10 × 1.5 = 15 of weight against a's 20
    idx, pose = mode_estimate(particles, log_w, 0.2, 0.1)
    assert idx < 20
    assert np.allclose(pose[:2], a[:, :2].mean(axis=0), atol=0.02)
    assert abs(abs(pose[2]) - np.pi) < 0.011


def test_mode_estimate_of_a_large_cloud_stays_bounded_and_finds_the_heavier_cluster() -> None:
    """50,000 particles: the density is taken over the heaviest ones only (no 50,000² matrix)."""
    rng = np.random.default_rng(4)
    n = 50_000
    a = np.column_stack(
        [rng.normal(0.0, 0.05, n // 2), rng.normal(0.0, 0.05, n // 2), np.zeros(n // 2)]
    )
    b = np.column_stack(
        [rng.normal(3.0, 0.05, n // 2), rng.normal(0.0, 0.05, n // 2), np.zeros(n // 2)]
    )
    log_w = np.concatenate([np.zeros(n // 2), np.full(n // 2, np.log(2.0))])
    idx, pose = mode_estimate(np.vstack([a, b]), log_w, 0.2, 0.1)
    assert idx >= n // 2
    assert np.allclose(pose[:2], [3.0, 0.0], atol=0.01)


def test_gaussian_draws_have_the_windows_mean_and_covariance() -> None:
    """20,000 Gaussian draws: their mean and covariance equal q's moments (plus each step's
    uniform spread) within sampling error; the evidence equals the grid draw's."""
    n = 20_000
    dx = np.arange(5) - 2
    scores = np.broadcast_to((255 * 2 * (dx + 2))[None, None, None, :], (n, 3, 5, 5)).astype(
        np.int64
    )
    nll = prior_nll(np.zeros((n, 3)), INC, NOISE, MATCH, CELL)
    res = _result(scores)
    g = draw(res, nll, 0.5, MATCH, CELL, np.random.default_rng(5), gaussian=True)
    grid = draw(res, nll, 0.5, MATCH, CELL, np.random.default_rng(5))
    assert np.allclose(g.log_evidence, grid.log_evidence)
    logq = 0.5 * scores[0].reshape(-1) / 255.0 - nll[0].reshape(-1)
    q = np.exp(logq - logq.max())
    q /= q.sum()
    kk, jj, ii = np.meshgrid([-0.02, 0.0, 0.02], dx * CELL, dx * CELL, indexing="ij")
    offs = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], axis=-1)
    mu = q @ offs
    cov = (offs - mu).T @ ((offs - mu) * q[:, None]) + np.diag(
        np.array([CELL, CELL, 0.02]) ** 2 / 12
    )
    assert np.allclose(g.shift.mean(axis=0), mu, atol=4 * np.sqrt(np.diag(cov) / n))
    got = np.cov(g.shift.T)
    assert np.allclose(np.diag(got), np.diag(cov), rtol=0.05)
    se = np.sqrt(np.outer(np.diag(cov), np.diag(cov)) / n)  # of an off-diagonal entry
    assert np.all(np.abs(got - cov) < 4 * se + 1e-12)
    # continuous: the draws are not on the window's cells
    assert np.unique(np.round(g.shift[:, 0], 9)).size > 1000
