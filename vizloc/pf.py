"""Particle-filter core shared by the route filter and PF-SLAM.

Weights are kept as log weights. With ``w_i = exp(l_i - logsumexp(l))``:

* log-sum-exp: ``logsumexp(l) = m + log Σ exp(l_i - m)`` with ``m = max l`` (no overflow);
* effective sample size: ``ESS = 1 / Σ w_i²`` (Kong, Liu & Wong 1994), N for equal weights, 1 for
  a single surviving particle;
* systematic resampling (Kitagawa 1996; Douc & Cappé 2005): one uniform ``u ~ U[0, 1/N)``, the
  points ``u + k/N`` looked up in the cumulative weights. Particle i is copied ``⌊N w_i⌋`` or
  ``⌈N w_i⌉`` times, the lowest-variance of the standard schemes.

A step where every likelihood is ``-inf`` (or NaN) carries no information: :func:`log_normalize`
returns uniform weights instead of NaN, so the filter keeps going.
"""

from __future__ import annotations

import numpy as np


def logsumexp(a: np.ndarray) -> float:
    """``log Σ exp(a)`` over all elements, stable; ``-inf`` for an empty or all ``-inf`` input."""
    a = np.asarray(a, dtype=np.float64)
    if a.size == 0:
        return float("-inf")
    m = float(np.max(a))
    if not np.isfinite(m):
        return m if m == np.inf else float("-inf")
    return m + float(np.log(np.sum(np.exp(a - m))))


def log_normalize(log_w: np.ndarray) -> np.ndarray:
    """Normalise log weights so that ``Σ exp(out) = 1``.

    Parameters
    ----------
    log_w: ``(N,)`` log weights; ``-inf`` is a zero weight, NaN is treated as ``-inf``.

    Returns
    -------
    ``(N,)`` float64. When no weight is finite (every likelihood ``-inf``), uniform ``-log N``.
    """
    lw = np.asarray(log_w, dtype=np.float64)
    n = lw.shape[0]
    if n == 0:
        return lw.copy()
    m = float(np.max(lw))
    if np.isfinite(m):  # no NaN (the max would be NaN) and no +inf: logsumexp's sum, inlined
        return lw - (m + float(np.log(np.sum(np.exp(lw - m)))))
    lw = np.where(np.isnan(lw), -np.inf, lw)
    # +inf weights: those particles share all the mass.
    pos_inf = np.isposinf(lw)
    if pos_inf.any():
        return np.where(pos_inf, -np.log(pos_inf.sum()), -np.inf)
    total = logsumexp(lw)
    if not np.isfinite(total):
        return np.full(n, -np.log(n))
    return lw - total


def normalized_weights(log_w: np.ndarray) -> np.ndarray:
    """Linear weights ``(N,)`` float64 summing to 1, from (unnormalised) log weights."""
    return np.exp(log_normalize(log_w))


def effective_sample_size(log_w: np.ndarray) -> float:
    """``1 / Σ w²`` with ``w`` the normalised weights; in ``[1, N]``."""
    w = normalized_weights(log_w)
    if w.size == 0:
        return 0.0
    return float(1.0 / np.sum(w * w))


def systematic_resample(log_w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of the particles to keep, ``(N,)`` int64, by systematic resampling.

    One draw ``u ~ U[0, 1)`` from ``rng``; positions ``(u + k) / N`` for ``k = 0 … N-1`` are looked
    up in the cumulative normalised weights.
    """
    w = normalized_weights(log_w)
    n = w.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(w)
    cumulative[-1] = 1.0  # guard against round-off leaving the last bin short
    return np.searchsorted(cumulative, positions, side="right").astype(np.int64)


def weighted_mean_std(values: np.ndarray, log_w: np.ndarray) -> tuple[float, float]:
    """Weighted mean and standard deviation of ``(N,)`` values under the log weights."""
    w = normalized_weights(log_w)
    v = np.asarray(values, dtype=np.float64)
    mean = float(np.sum(w * v))
    var = float(np.sum(w * (v - mean) ** 2))
    return mean, float(np.sqrt(max(var, 0.0)))


def weighted_quantiles(values: np.ndarray, log_w: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Weighted quantiles of ``(N,)`` values at probabilities ``q`` ``(Q,)`` (inverse CDF)."""
    w = normalized_weights(log_w)
    order = np.argsort(values, kind="stable")
    cdf = np.cumsum(w[order])
    cdf[-1] = 1.0
    idx = np.searchsorted(cdf, np.asarray(q, dtype=np.float64), side="left")
    return np.asarray(values, dtype=np.float64)[order][np.clip(idx, 0, len(order) - 1)]
