"""The route filter's estimate of where the vehicle is, from its weighted particles."""

from __future__ import annotations

import numpy as np

from vizloc import pf
from vizloc.route.filter_types import RouteFilterConfig, RouteModel


def margin_m(model: RouteModel, cfg: RouteFilterConfig) -> float:
    """How far beyond an end of the map a particle may stand (``outside_margin_kf`` spacings)."""
    return cfg.outside_margin_kf * model.keyframe_spacing_m


def top_matches(z_clean: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` highest z, best first."""
    n = min(n, z_clean.size)
    top = np.argpartition(-z_clean, n - 1)[:n]
    return top[np.argsort(-z_clean[top], kind="stable")]


def estimate_mode(
    particles: np.ndarray, log_w: np.ndarray, model: RouteModel, cfg: RouteFilterConfig
) -> tuple[float, float, float, float]:
    """Mode-seeking estimate: the weighted mean inside the heaviest window.

    Returns ``(estimate_s_m, spread_m, mass, speed_mps)``: spread is the weighted standard
    deviation of the particles around the estimate within the window's neighbourhood (±5
    radii), mass the weight within ``converged_radius_kf`` spacings of the estimate, speed the
    weighted mean signed speed of those particles. The window ranges over the map and its
    margins, so the estimate may lie outside the map; particles beyond the margins (which
    :func:`~vizloc.route.filter.predict` never returns) count in the end bins.
    """
    s = particles[:, 0]
    w = pf.normalized_weights(log_w)
    radius = cfg.converged_radius_kf * model.keyframe_spacing_m
    margin = margin_m(model, cfg)
    lo_m, hi_m = model.start_m - margin, model.end_m + margin
    n_bins = max(8, int(np.ceil((hi_m - lo_m) / radius)))
    width = (hi_m + 1e-9 - lo_m) / n_bins
    bins = np.clip(((s - lo_m) / width).astype(np.int64), 0, n_bins - 1)
    hist = np.bincount(bins, weights=w, minlength=n_bins)
    # Heaviest pair of adjacent bins (a window of 2 radii), then refine with the weighted mean.
    pair = hist[:-1] + hist[1:] if n_bins > 1 else hist
    b = int(np.argmax(pair))
    lo, hi = lo_m + width * b, lo_m + width * min(b + 2, n_bins)  # bin edges b and b + 2
    inside = ((s >= lo) | (b == 0)) & ((s <= hi) | (b + 2 >= n_bins))
    w_in = w[inside]
    centre = float(np.sum(w_in * s[inside]) / max(np.sum(w_in), 1e-300))
    near = np.abs(s - centre) <= radius
    w_near = w[near]
    w_near_sum = np.sum(w_near)
    if w_near_sum > 0:
        centre = float(np.sum(w_near * s[near]) / w_near_sum)
    near = np.abs(s - centre) <= radius
    w_near = w[near]
    mass = float(np.sum(w_near))
    speed = float(np.sum(w_near * particles[near, 1]) / mass) if mass > 0 else 0.0
    hood = np.abs(s - centre) <= 5 * radius
    wh = w[hood]
    spread = float(np.sqrt(np.sum(wh * (s[hood] - centre) ** 2) / max(np.sum(wh), 1e-300)))
    if mass < 0.5:  # multi-modal: report the global spread
        _mean, std = pf.weighted_mean_std(s, log_w)
        spread = max(spread, std)
    return centre, spread, mass, speed


def reported_estimate(
    localization: str,
    estimate: float,
    mass: float,
    top: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> float:
    """The estimate a step reports: the particles' (:func:`estimate_mode`), or, before the
    first fix while their heaviest window holds less than ``converged_mass``, this frame's best
    match ``top[0]``: the particles are then spread thin over the route and both directions,
    their heaviest window is mostly the prior, and the posterior is about the likelihood,
    whose maximum is that match."""
    if localization == "searching" and mass < cfg.converged_mass and top.size:
        return float(model.keyframe_s_m[top[0]])
    return estimate
