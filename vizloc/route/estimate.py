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


# The weight near the particles' mode on the map that makes it a hypothesis of its own, before
# the first fix (:func:`own_mode_mass`) and after the vehicle left the map (a third of the 0.6 a
# fix needs): a kidnap at the map's end forms a new
# mode with 0.2-0.3 before it is a fix, while off the map the particles' heaviest window holds
# 0.02-0.17 on 90 % of the steps (Nordland queries driving 100-400 frames past an end of a
# 1,000-frame map)
NEW_MODE_MASS = 0.2


def reported_estimate(
    localization: str,
    estimate: float,
    mass: float,
    top: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> float:
    """The estimate a step reports: the particles' (:func:`estimate_mode`), or, before the
    first fix while their heaviest window holds less than :func:`own_mode_mass`, this frame's
    best match ``top[0]``: the particles are then spread thin over the route and both
    directions, their heaviest window is mostly the prior, and the posterior is about the
    likelihood, whose maximum is that match. A window holding that much is a hypothesis the
    last frames formed, and a better guess than one frame's best match (measured:
    docs/localization.md, "A sharper search")."""
    if localization == "searching" and mass < own_mode_mass(model, cfg) and top.size:
        return float(model.keyframe_s_m[top[0]])
    return estimate


def own_mode_mass(model: RouteModel, cfg: RouteFilterConfig) -> float:
    """The weight the particles' heaviest window must hold to be a hypothesis of its own
    before the first fix: :data:`NEW_MODE_MASS`, or twice what a uniform prior puts in the
    window (2 radii of the map and its margins, 6 / (M + 9) for M key frames) where that is
    more: on a map of fewer than ~50 key frames the prior alone would hold 0.2 there."""
    window = 2 * cfg.converged_radius_kf * model.keyframe_spacing_m
    span = model.end_m - model.start_m + 2 * margin_m(model, cfg)
    return max(NEW_MODE_MASS, min(1.0, 2 * window / max(span, 1e-9)))


def side_of_map(s_m: float, model: RouteModel) -> int:
    """``-1`` before the map's start, ``+1`` beyond its end, ``0`` on it."""
    return -1 if s_m < model.start_m else (1 if s_m > model.end_m else 0)


def left_map_after(
    left_map: int, previous: str, localization: str, estimate: float, model: RouteModel
) -> int:
    """The end of the map the vehicle left it through, after this step (0: none).

    Set when the estimate of a ``localized`` filter goes beyond an end (the mode it trusted
    drove off the map; a lost mode that drifts past an end is no such evidence); kept while
    the filter is not ``localized`` again, so a vehicle that left the map stays beyond its end
    even once the particles that followed it are re-drawn over the route."""
    if localization == "localized":
        return 0
    side = side_of_map(estimate, model)
    if side and previous == "localized":
        return side
    return left_map


def reported_position(
    localization: str,
    estimate: float,
    mass: float,
    top: np.ndarray,
    left_map: int,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> tuple[float, bool]:
    """``(the estimate a step reports, whether it says the vehicle is beyond an end of the
    map)``.

    After the vehicle left the map (``left_map``, :func:`left_map_after`) and until it is
    localized again: the estimate while it is still beyond that end, else the end itself,
    unless the particles hold a new hypothesis on the map (a kidnap at the map's end: at least
    :data:`NEW_MODE_MASS` of the weight near their estimate). Otherwise
    :func:`reported_estimate`, beyond an end when that is the particles' estimate and it lies
    there."""
    side = side_of_map(estimate, model)
    new_mode = side == 0 and mass >= NEW_MODE_MASS
    if left_map and localization != "localized" and not new_mode:
        end = model.end_m if left_map > 0 else model.start_m
        return (estimate if side == left_map else end), True
    reported = reported_estimate(localization, estimate, mass, top, model, cfg)
    return reported, bool(side != 0 and reported == estimate)
