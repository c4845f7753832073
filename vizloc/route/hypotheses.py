"""New hypotheses for the route filter (:mod:`vizloc.route.filter`): the prior's particles, the
sequence matches that three recent frames agree on, the injected particles, and the test that a
sequence match elsewhere outscores the mode.

A sequence match: a best match of this frame and a best match of an earlier one imply a speed,
and a third frame confirms it (one of its best matches lies where that speed puts the vehicle
then) — in either direction and at any speed, the shortest evidence that tells a moving
vehicle from two chance matches. Injected particles start from such matches, half of them;
the rest are drawn from the prior, uniformly over the route.
"""

from __future__ import annotations

import numpy as np

from vizloc.route.filter_types import RouteFilterConfig, RouteModel

__all__ = [
    "alternative_run",
    "injected_particles",
    "outscored",
    "prior_speeds",
    "speed_candidates",
    "uniform_particles",
]


def prior_speeds(
    n: int, model: RouteModel, cfg: RouteFilterConfig, rng: np.random.Generator
) -> np.ndarray:
    """``(n,)`` signed speeds from the initial prior (log-uniform magnitude, either direction)."""
    lo, hi = np.log(cfg.speed_prior_min_rel), np.log(cfg.speed_prior_max_rel)
    mag = model.nominal_speed_mps * np.exp(rng.uniform(lo, hi, n))
    sign = np.where(rng.random(n) < cfg.reverse_fraction, -1.0, 1.0)
    return sign * mag


def uniform_particles(
    n: int, model: RouteModel, cfg: RouteFilterConfig, rng: np.random.Generator
) -> np.ndarray:
    s = rng.uniform(model.start_m, model.end_m, n)
    return np.stack([s, prior_speeds(n, model, cfg, rng)], axis=1)


def speed_candidates(
    s_now: np.ndarray,
    t_s: float,
    recent_top: np.ndarray | None,
    model: RouteModel,
    cfg: RouteFilterConfig,
    min_speed_mps: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(position_m (C,), speed_mps (C,), dt_s (C,))``: hypotheses the recent best matches
    agree on, and the time between the two matches that gave each its speed (at least
    ``min_speed_mps``: a moving camera's sequence does not stand on one key frame).

    Every pair (a best match ``s_i`` of this frame, a best match of an earlier frame) implies a
    speed ``v``; the pair is kept when a third frame confirms it (one of its best matches lies
    within ``agree_radius_kf`` spacings of ``s_i - v (t - t')``): a three-frame sequence match,
    the shortest that tells a moving vehicle from two chance matches.
    """
    empty = np.zeros(0), np.zeros(0), np.zeros(0)
    if recent_top is None or s_now.size == 0:
        return empty
    rows = np.isfinite(recent_top[:, 0]) & (recent_top[:, 0] < t_s)
    if np.count_nonzero(rows) < 2:
        return empty
    t_past = recent_top[rows, 0]  # (H,)
    s_past = recent_top[rows, 1:]  # (H, k), NaN where fewer matches
    dt = t_s - t_past  # (H,)
    # v[h, i, j] = (s_now[i] - s_past[h, j]) / dt[h]
    v = (s_now[None, :, None] - s_past[:, None, :]) / dt[:, None, None]
    # predicted place at every past frame g: s_now[i] - v * dt[g]  -> (H, k, k, G)
    pred = s_now[None, :, None, None] - v[..., None] * dt[None, None, None, :]
    near = np.abs(pred[..., None] - s_past[None, None, None, :, :])  # (H, k, k, G, k)
    radius = cfg.agree_radius_kf * model.keyframe_spacing_m
    hit = np.any(near <= radius, axis=-1)  # (H, k, k, G); NaN (no match) is never near
    own = np.eye(dt.size, dtype=bool)[:, None, None, :]  # the pair's own frame confirms nothing
    confirmed = np.any(hit & ~own, axis=-1)
    speed = np.abs(v)
    ok = confirmed & (speed <= cfg.speed_max_rel * model.nominal_speed_mps)
    ok &= speed >= min_speed_mps  # NaN (no match) fails both
    h_idx, i_idx, j_idx = np.nonzero(ok)
    return s_now[i_idx], v[h_idx, i_idx, j_idx], dt[h_idx]


def _kept_speed(cfg: RouteFilterConfig, speed_mps: float | None) -> float | None:
    """The mode's speed ``speed_mps`` if new hypotheses keep it (None before the first fix,
    for a standing or unknown mode, or with ``inject_speed_sigma_log`` 0), else None."""
    if cfg.inject_speed_sigma_log > 0 and speed_mps is not None and abs(speed_mps) > 1e-9:
        return speed_mps
    return None


def _picks(
    cand_v: np.ndarray,
    n: int,
    kept: float | None,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """``(n,)`` indices into the sequence matches: uniformly, or, keeping the mode's speed
    ``kept``, ∝ ``exp(-½ (ln(|v| / |v_mode|) / σ)²)`` in its direction, plus the floor."""
    if kept is None:
        return rng.integers(0, cand_v.size, n)
    with np.errstate(divide="ignore"):
        ratio = np.log(np.abs(cand_v) / abs(kept)) / cfg.inject_speed_sigma_log
    same_way = np.sign(cand_v) == np.sign(kept)
    p = np.where(same_way, np.exp(-0.5 * ratio**2), 0.0) + cfg.inject_speed_floor
    return rng.choice(cand_v.size, size=n, p=p / p.sum())


def injected_particles(
    n: int,
    z_clean: np.ndarray | None,
    top: np.ndarray,
    candidates: tuple[np.ndarray, np.ndarray, np.ndarray],
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
    speed_mps: float | None = None,
) -> np.ndarray:
    """``(n, 2)`` new hypotheses: half at this frame's best matches, half uniform.

    The data-driven half starts from the hypotheses three recent frames agree on
    (``candidates``: :func:`speed_candidates` of the best matches ``top``) when there are
    any, else at the best matches (∝ ``exp(λ z)``) with a prior speed. ``speed_mps``: the
    mode's speed once the filter had a fix (None before): then the sequence matches are drawn
    by how well their speed agrees with it, and a best match without one takes that speed
    (``inject_speed_sigma_log``, ``inject_speed_floor``): a vehicle found elsewhere, after a
    kidnap, drives on at the speed it had.
    """
    out = uniform_particles(n, model, cfg, rng)
    if z_clean is None or top.size == 0:
        return out
    n_top = n // 2
    spacing = model.keyframe_spacing_m
    cand_s, cand_v, cand_dt = candidates
    kept = _kept_speed(cfg, speed_mps)
    if cand_s.size:
        pick = _picks(cand_v, n_top, kept, cfg, rng)
        s = cand_s[pick]
        v = cand_v[pick] * np.exp(rng.normal(0.0, cfg.resample_speed_jitter_log, n_top))
        # each match is uncertain by about a spacing: so is the speed, over the pair's Δt
        sigma_v = cfg.inject_speed_jitter_kf * spacing / cand_dt[pick]
        v = v + rng.normal(0.0, 1.0, n_top) * sigma_v
    else:
        zt = z_clean[top]
        p = np.exp(cfg.likelihood_lambda * (zt - zt.max()))
        s = model.keyframe_s_m[top[rng.choice(top.size, size=n_top, p=p / p.sum())]]
        v = out[:n_top, 1]
        if kept is not None:
            v = kept * np.exp(rng.normal(0.0, cfg.inject_speed_sigma_log, n_top))
    out[:n_top, 0] = s + rng.uniform(-0.5, 0.5, n_top) * spacing
    out[:n_top, 1] = v
    return out


def outscored(
    last_m: float,
    z_clean: np.ndarray | None,
    cand_s: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> bool:
    """Whether a three-frame sequence match (``cand_s``: the places of
    :func:`speed_candidates`) ends at a key frame whose z is at least ``alternative_z`` and
    that much above every key frame near ``last_m`` (within ``converged_radius_kf`` + 1
    spacings: the mode and the step it moved since)."""
    if z_clean is None or cand_s.size == 0 or not np.isfinite(last_m):
        return False
    z_cand = z_clean[np.clip(np.searchsorted(model.keyframe_s_m, cand_s), 0, z_clean.size - 1)]
    if z_cand.max() < cfg.alternative_z:
        return False
    radius = (cfg.converged_radius_kf + 1) * model.keyframe_spacing_m
    near = np.abs(model.keyframe_s_m - last_m) <= radius
    z_near = float(np.max(z_clean[near])) if near.any() else 0.0
    return bool(np.any((z_cand >= cfg.alternative_z) & (z_cand - z_near >= cfg.alternative_z)))


def alternative_run(
    previous: int,
    lost: bool,
    informative: float,
    last_m: float,
    z_clean: np.ndarray | None,
    cand_s: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> int:
    """Steps in a row on which a sequence match elsewhere outscored the mode (:func:`outscored`;
    not where the map's texture factor ``informative`` is at its floor, a snowed-in plain where
    chance sequences score so), ``previous`` before this step. Once the run reached
    ``alternative_steps`` it holds for up to ``alternative_hold`` more steps while the filter is
    ``lost`` (the new place's next frames may match weakly for a while); 0 when off."""
    if cfg.alternative_steps == 0:
        return 0
    if informative > cfg.observation_weight_min and outscored(last_m, z_clean, cand_s, model, cfg):
        return previous + 1
    held = cfg.alternative_steps <= previous < cfg.alternative_steps + cfg.alternative_hold
    return previous + 1 if lost and held else 0
