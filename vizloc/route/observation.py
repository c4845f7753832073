"""The route filter's observation model: which key frames a step scores, K(t) calibrated per
key frame, standard scores against the frame's background, z at the particles, how much a frame
tells (its weight) and the map around the estimate, and the log likelihood.

See :mod:`vizloc.route.filter` for the equations in context.
"""

from __future__ import annotations

import numpy as np

from vizloc import pf
from vizloc.route.filter_types import FilterState, RouteFilterConfig, RouteModel


def keyframes_to_score(
    state: FilterState,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Which key frames to score this step: ``(subset, random_part)`` or ``(None, None)`` = all.

    Once localized: every key frame within ``subset_margin_kf`` of a key frame that holds
    at least 1 % of the weight (so two clusters cost two windows, not the whole stretch between them),
    plus ``subset_random`` random key frames, which also estimate the background of K.
    """
    m = model.keyframe_s_m.shape[0]
    if not state.converged:
        return None, None
    w = pf.normalized_weights(state.log_w)
    nearest = np.clip(np.searchsorted(model.keyframe_s_m, state.particles[:, 0]), 0, m - 1)
    # at least 1 % of the weight: the freshly injected hypotheses (a few particles each, at
    # the mean weight) are not worth a window of their own; they are scored again once the
    # filter is no longer localized
    held = np.bincount(nearest, weights=w, minlength=m) >= 0.01
    r = max(1, int(np.ceil(cfg.subset_margin_kf)))
    c = np.concatenate([[0], np.cumsum(held)])
    lo = np.clip(np.arange(m) - r, 0, m)
    hi = np.clip(np.arange(m) + r + 1, 0, m)
    window = np.flatnonzero(c[hi] - c[lo] > 0)
    if window.size + cfg.subset_random >= m // 2:
        return None, None
    random_part = rng.choice(m, size=cfg.subset_random, replace=False)
    chosen = np.zeros(m, dtype=bool)  # the sorted union of both, as np.union1d gives it
    chosen[window] = True
    chosen[random_part] = True
    return np.flatnonzero(chosen), random_part


def keyframe_normalise(
    scores: np.ndarray,
    idx: np.ndarray,
    state: FilterState,
    cfg: RouteFilterConfig,
    background: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K - mean_j (S,), new kf_mean (M,), new kf_count (M,))`` for scored key frames ``idx``.

    The mean of key frame j is updated with ``w = max(α, 1 / (count_j + 1))`` (a plain mean
    at first, then exponential); it is subtracted once ``count_j ≥ keyframe_mean_min_count``.
    ``background``: positions in ``idx`` of the key frames scored as the frame's random
    sample of the map (None: every key frame was scored); only those update their means. A
    mean is a key frame's score against frames of *other* places: the key frames under the
    particles, scored because the query is there, would learn the scores of their own matches
    and lose them when the query comes back (a route driven twice, a kidnap backwards).
    """
    if state.kf_mean is None or state.kf_count is None:
        return np.asarray(scores, dtype=np.float64), np.zeros(0), np.zeros(0, dtype=np.int64)
    k = np.asarray(scores, dtype=np.float64)
    mean = state.kf_mean[idx]
    count = state.kf_count[idx]
    adjusted = k - np.where(count >= cfg.keyframe_mean_min_count, mean, 0.0)
    w = np.maximum(cfg.keyframe_mean_alpha, 1.0 / (count + 1.0))
    new_mean = state.kf_mean.copy()
    new_count = state.kf_count.copy()
    learn = np.isfinite(k)
    if background is not None:
        sampled = np.zeros(k.size, dtype=bool)
        sampled[background] = True
        learn &= sampled
    new_mean[idx[learn]] = (mean + w * (k - mean))[learn]
    new_count[idx[learn]] = count[learn] + 1
    return adjusted, new_mean, new_count


def standard_scores(scores: np.ndarray, background: np.ndarray) -> np.ndarray:
    """``(S,)`` z-scores of K against the background sample (median / 1.4826·MAD)."""
    bg = np.asarray(background, dtype=np.float64)
    if not np.isfinite(bg).all():
        bg = bg[np.isfinite(bg)]
    if bg.size == 0:
        return np.full(np.shape(scores), np.nan)
    med = _median(bg)
    mad = _median(np.abs(bg - med)) * 1.4826
    if not mad > 1e-12:
        mad = float(np.std(bg)) or 1.0
    return (np.asarray(scores, dtype=np.float64) - med) / mad


def _median(x: np.ndarray) -> float:
    """``np.median`` of a non-empty finite 1-D array (the same value, without its overhead)."""
    half = x.size // 2
    if x.size % 2:
        return float(np.partition(x, half)[half])
    part = np.partition(x, (half - 1, half))
    return float((part[half - 1] + part[half]) / 2.0)


def clean_z(z_full: np.ndarray) -> np.ndarray | None:
    """z with non-finite entries set to the frame's worst finite z; None if none is finite."""
    finite = np.isfinite(z_full)
    if finite.all():
        return np.array(z_full, copy=True)
    if not finite.any():
        return None
    return np.where(finite, z_full, np.min(z_full[finite]))


def z_at(s_m: np.ndarray, z_clean: np.ndarray, model: RouteModel) -> np.ndarray:
    """``(N,)`` z interpolated at arc lengths ``s_m``; 0 (the background) outside the map."""
    z = np.interp(s_m, model.keyframe_s_m, z_clean)
    outside = (s_m < model.start_m) | (s_m > model.end_m)
    return np.where(outside, 0.0, z)


def competitors(z_full: np.ndarray, sampled: np.ndarray | None, margin_z: float) -> float:
    """How many key frames of the map match this frame about as well as its best match.

    The share of a random sample of key frames (``sampled``; None = every key frame was scored)
    whose z lies within ``margin_z`` of the frame's best z, times the map's size: a few for a
    frame that shows a distinctive place, hundreds for a featureless one (a snowed-in plain).
    """
    z_clean = clean_z(z_full)
    if z_clean is None:
        return float(z_full.size)
    z_max = float(np.max(z_clean))
    sample = z_clean if sampled is None or sampled.size == 0 else z_clean[sampled]
    return float(np.mean(sample >= z_max - margin_z)) * z_full.size


def observation_weight(n_competitors: float, cfg: RouteFilterConfig) -> float:
    """The weight ω in [``observation_weight_min``, 1] of a frame's evidence.

    ``ω = √(informative_competitors / n_competitors)`` (at most 1): when many places of the
    map match a frame as well as its best match, the frame says little about which it shows.
    """
    if cfg.informative_competitors <= 0 or n_competitors <= 0:
        return 1.0
    ratio = min(1.0, cfg.informative_competitors / n_competitors)
    return float(max(cfg.observation_weight_min, np.sqrt(ratio)))


def map_informativeness(s_m: float, model: RouteModel, cfg: RouteFilterConfig) -> float:
    """How much the map can tell near arc length ``s_m``, in [0, 1] (it scales ω).

    ``min(1, t / bland_texture_rel)^bland_power``, ``t`` the mean relative texture of the
    five key frames around ``s_m``: a winter map's snowed-in plain shows little, so a query
    frame there scores low at the true key frame and about as high at chance places elsewhere;
    taking that as evidence against the mode dissolves it, while a bland stretch says nothing.
    1 without texture figures, with ``bland_power`` 0, or for a non-finite ``s_m``.
    """
    tex = model.keyframe_texture_rel
    if tex is None or cfg.bland_power == 0 or not np.isfinite(s_m):
        return 1.0
    j = int(np.clip(np.searchsorted(model.keyframe_s_m, s_m), 0, tex.size - 1))
    t = float(np.mean(tex[max(0, j - 2) : j + 3]))
    return min(1.0, t / cfg.bland_texture_rel) ** cfg.bland_power


def log_likelihood(
    s_m: np.ndarray,
    z_full: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
    weight: float = 1.0,
) -> np.ndarray:
    """``(N,)`` log likelihood of each particle's arc length given z over all key frames ``(M,)``.

    Key frames that were not scored carry z = 0 (the background level), as does a particle
    outside the map; non-finite z counts as the frame's worst score, and a frame with no finite
    z at all is uninformative (all zeros). ``weight`` (the frame's ω) scales λ: a frame of
    little evidence moves the weights little, and the filter coasts on its motion model.
    """
    z_clean = clean_z(z_full)
    if z_clean is None:  # no information in this frame (e.g. every score -inf or NaN)
        return np.zeros(np.shape(s_m))
    z_max = max(float(np.max(z_clean)), 0.0)
    like = np.exp(weight * cfg.likelihood_lambda * (z_at(s_m, z_clean, model) - z_max))
    return np.log(like + cfg.likelihood_floor)
