"""Visual localization along a mapped route with a particle filter (Schlachtman 2010, §3.2.8).

State of particle i: arc length along the mapped route ``s_m`` and speed ``v_mps``.

Initialisation (global, no position prior): ``s ~ U[0, L]``; ``v ~ v_map · exp(N(0, σ²))``
clipped to ``[v_min, v_max]``, with ``v_map`` the reference drive's median speed.

Motion (constant speed with noise, or an odometry speed when one is given)::

    v' = clip(v + N(0, σ_v² dt), v_min, v_max)      (or v' = v_odo + N(0, σ_odo²))
    s' = s + v' dt + N(0, σ_s² dt)

Observation: the scorer's K(t) over the scored key frames is standardised against the
background — ``z_j = (K_j - median) / (1.4826 MAD)`` of the randomly sampled (or all) key
frames — then interpolated at each particle's arc length. The likelihood is bounded below so a
single bad frame cannot kill every particle::

    L_i = exp(λ (z(s_i) - z_max)) + ε

Weights are kept in log space. Resampling is systematic, when ESS < ``resample_ess_fraction``·N.
Recovery from a kidnap follows AMCL's augmented MCL (Thrun et al., Probabilistic Robotics,
Table 8.3): ``w_slow``/``w_fast`` track the mean likelihood; at resampling a fraction
``max(0, 1 - w_fast / w_slow)`` of the particles is drawn afresh from the uniform prior.

Once converged, only the key frames under the particles (plus a random sample that keeps the
background statistics honest) are scored, so the cost per frame stops growing with the map.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vizloc import pf
from vizloc.errors import ConfigError


@dataclass(frozen=True)
class RouteFilterConfig:
    """Parameters of the route particle filter (speeds relative to the map drive's ``v_map``).

    particles: number of particles N.
    speed_min_rel, speed_max_rel: speed bounds, as multiples of ``v_map``.
    speed_prior_sigma_log: the initial speed is ``v_map · exp(N(0, σ²))`` (log-normal about the
        reference drive's speed: a vehicle on the same route tends to drive at a like speed).
    speed_noise_rel: σ_v of the speed random walk, multiples of ``v_map`` per √s.
    resample_speed_jitter_log: at resampling, the second and later copies of a particle get
        their speed multiplied by ``exp(N(0, σ²))``.
    keyframe_mean_alpha, keyframe_mean_min_count: each key frame's running mean score over the
        query frames that scored it (exponential, rate α, plain mean for the first 1/α) is
        subtracted from its K once it has this many samples: a key frame that matches
        everything (sky, fog, a blank wall) stops attracting the particles.
    position_noise_kf: σ_s, in key-frame spacings per √s.
    odometry_noise_rel: σ of an odometry speed, multiples of ``v_map``.
    likelihood_lambda: λ, sharpness of the likelihood in standard scores.
    likelihood_floor: ε, the floor of every particle's likelihood.
    resample_ess_fraction: resample when ESS < this · N.
    alpha_slow, alpha_fast: AMCL averaging rates of the mean likelihood.
    max_inject_fraction: cap on the particles re-drawn per resampling.
    converged_radius_kf: the filter calls itself converged when ``converged_mass`` of the weight
        lies within this many key-frame spacings of the estimate.
    converged_mass: see above.
    subset_margin_kf: once converged, score key frames within the particle range ± this margin.
    subset_random: and this many random key frames besides.
    top_k: best-matching key frames recorded per step.
    """

    particles: int = 2000
    speed_min_rel: float = 0.0
    speed_max_rel: float = 2.5
    speed_prior_sigma_log: float = 0.15
    speed_noise_rel: float = 0.03
    resample_speed_jitter_log: float = 0.05
    keyframe_mean_alpha: float = 0.01
    keyframe_mean_min_count: int = 5
    position_noise_kf: float = 0.3
    odometry_noise_rel: float = 0.05
    likelihood_lambda: float = 0.3
    likelihood_floor: float = 1e-3
    resample_ess_fraction: float = 0.5
    alpha_slow: float = 0.02
    alpha_fast: float = 0.3
    max_inject_fraction: float = 0.1
    converged_radius_kf: float = 3.0
    converged_mass: float = 0.6
    subset_margin_kf: float = 10.0
    subset_random: int = 64
    top_k: int = 5

    def validate(self) -> None:
        checks = [
            ("particles", 10 <= self.particles <= 1_000_000, "must be in [10, 1e6]"),
            ("speed_min_rel", self.speed_min_rel >= 0, "must be >= 0"),
            ("speed_max_rel", self.speed_max_rel > self.speed_min_rel, "must exceed speed_min_rel"),
            ("speed_noise_rel", self.speed_noise_rel >= 0, "must be >= 0"),
            ("position_noise_kf", self.position_noise_kf >= 0, "must be >= 0"),
            ("likelihood_lambda", self.likelihood_lambda > 0, "must be > 0"),
            ("likelihood_floor", 0 < self.likelihood_floor < 1, "must be in (0, 1)"),
            ("resample_ess_fraction", 0 < self.resample_ess_fraction <= 1, "must be in (0, 1]"),
            ("alpha_slow", 0 < self.alpha_slow < self.alpha_fast <= 1, "need 0 < slow < fast ≤ 1"),
            ("max_inject_fraction", 0 <= self.max_inject_fraction <= 1, "must be in [0, 1]"),
            ("converged_mass", 0 < self.converged_mass <= 1, "must be in (0, 1]"),
            ("converged_radius_kf", self.converged_radius_kf > 0, "must be > 0"),
            ("subset_random", self.subset_random >= 8, "must be >= 8"),
            ("top_k", self.top_k >= 1, "must be >= 1"),
            ("keyframe_mean_alpha", 0 <= self.keyframe_mean_alpha <= 1, "must be in [0, 1]"),
            ("resample_speed_jitter_log", self.resample_speed_jitter_log >= 0, "must be >= 0"),
        ]
        for name, ok, msg in checks:
            if not ok:
                raise ConfigError(name, f"{msg} (got {getattr(self, name)})")


@dataclass(frozen=True)
class RouteModel:
    """What the filter knows of the map: key-frame arc lengths and the drive's speed."""

    keyframe_s_m: np.ndarray  # (M,) increasing
    nominal_speed_mps: float
    keyframe_spacing_m: float

    @property
    def start_m(self) -> float:
        return float(self.keyframe_s_m[0])

    @property
    def end_m(self) -> float:
        return float(self.keyframe_s_m[-1])


@dataclass(frozen=True)
class FilterState:
    """The filter between steps. Arrays are never modified in place after construction."""

    particles: np.ndarray  # (N, 2) float64: s_m, v_mps
    log_w: np.ndarray  # (N,) float64, normalised
    w_slow: float
    w_fast: float
    converged: bool
    t_s: float | None  # time of the last processed frame
    kf_mean: np.ndarray | None = None  # (M,) running mean K of each key frame
    kf_count: np.ndarray | None = None  # (M,) how many query frames scored it


@dataclass(frozen=True)
class Update:
    """What one filter update did (the engine turns it into a :class:`~vizloc.route.engine.Step`)."""

    estimate_s_m: float
    spread_m: float
    ess: float
    resampled: bool
    injected: int
    converged: bool
    mean_likelihood: float
    log_w: np.ndarray  # (N,) normalised log weights after the update, before resampling


def _uniform_particles(
    n: int, model: RouteModel, cfg: RouteFilterConfig, rng: np.random.Generator
) -> np.ndarray:
    v_map = model.nominal_speed_mps
    s = rng.uniform(model.start_m, model.end_m, n)
    v = v_map * np.exp(rng.normal(0.0, cfg.speed_prior_sigma_log, n))
    v = np.clip(v, cfg.speed_min_rel * v_map, cfg.speed_max_rel * v_map)
    return np.stack([s, v], axis=1)


def init_state(model: RouteModel, cfg: RouteFilterConfig, rng: np.random.Generator) -> FilterState:
    """Global initialisation: particles uniform over the whole route, equal weights."""
    cfg.validate()
    n = cfg.particles
    return FilterState(
        particles=_uniform_particles(n, model, cfg, rng),
        log_w=np.full(n, -np.log(n)),
        w_slow=0.0,
        w_fast=0.0,
        converged=False,
        t_s=None,
        kf_mean=np.zeros(model.keyframe_s_m.shape[0]),
        kf_count=np.zeros(model.keyframe_s_m.shape[0], dtype=np.int64),
    )


def predict(
    state: FilterState,
    dt_s: float,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
    odometry_speed_mps: float | None = None,
) -> np.ndarray:
    """Motion model: the propagated particles ``(N, 2)`` (a new array)."""
    v_map = model.nominal_speed_mps
    n = state.particles.shape[0]
    dt = max(float(dt_s), 0.0)
    s = state.particles[:, 0]
    v = state.particles[:, 1]
    if odometry_speed_mps is not None:
        v_new = odometry_speed_mps + rng.normal(0.0, cfg.odometry_noise_rel * v_map, n)
    else:
        v_new = v + rng.normal(0.0, cfg.speed_noise_rel * v_map * np.sqrt(dt), n)
    v_new = np.clip(v_new, cfg.speed_min_rel * v_map, cfg.speed_max_rel * v_map)
    sigma_s = cfg.position_noise_kf * model.keyframe_spacing_m * np.sqrt(dt)
    s_new = s + v_new * dt + rng.normal(0.0, 1.0, n) * sigma_s
    s_new = np.clip(s_new, model.start_m, model.end_m)
    return np.stack([s_new, v_new], axis=1)


def keyframe_normalise(
    scores: np.ndarray, idx: np.ndarray, state: FilterState, cfg: RouteFilterConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K - mean_j (S,), new kf_mean (M,), new kf_count (M,))`` for scored key frames ``idx``.

    The mean of key frame j is updated with ``w = max(α, 1 / (count_j + 1))`` (a plain mean
    at first, then exponential); it is subtracted once ``count_j ≥ keyframe_mean_min_count``.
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
    finite = np.isfinite(k)
    new_mean[idx[finite]] = (mean + w * (k - mean))[finite]
    new_count[idx[finite]] = count[finite] + 1
    return adjusted, new_mean, new_count


def standard_scores(scores: np.ndarray, background: np.ndarray) -> np.ndarray:
    """``(S,)`` z-scores of K against the background sample (median / 1.4826·MAD)."""
    bg = np.asarray(background, dtype=np.float64)
    med = float(np.median(bg))
    mad = float(np.median(np.abs(bg - med))) * 1.4826
    if not mad > 1e-12:
        mad = float(np.std(bg)) or 1.0
    return (np.asarray(scores, dtype=np.float64) - med) / mad


def log_likelihood(
    s_m: np.ndarray,
    z_full: np.ndarray,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> np.ndarray:
    """``(N,)`` log likelihood of each particle's arc length given z over all key frames ``(M,)``.

    Key frames that were not scored carry z = 0 (the background level); non-finite z counts as
    the frame's worst score, and a frame with no finite z at all is uninformative (all zeros).
    """
    finite = np.isfinite(z_full)
    if not finite.any():  # no information in this frame (e.g. every score -inf or NaN)
        return np.zeros(np.shape(s_m))
    z_clean = np.where(finite, z_full, np.min(z_full[finite]))
    z_at = np.interp(s_m, model.keyframe_s_m, z_clean)
    z_max = float(np.max(z_clean))
    like = np.exp(cfg.likelihood_lambda * (z_at - z_max)) + cfg.likelihood_floor
    return np.log(like)


def keyframes_to_score(
    state: FilterState,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Which key frames to score this step: ``(subset, random_part)`` or ``(None, None)`` = all.

    Once converged: every key frame within ``subset_margin_kf`` of a key frame that holds
    particle weight (so two clusters cost two windows, not the whole stretch between them),
    plus ``subset_random`` random key frames, which also estimate the background of K.
    """
    m = model.keyframe_s_m.shape[0]
    if not state.converged:
        return None, None
    w = pf.normalized_weights(state.log_w)
    nearest = np.clip(np.searchsorted(model.keyframe_s_m, state.particles[:, 0]), 0, m - 1)
    held = np.bincount(nearest, weights=w, minlength=m) > 1.0 / len(w)
    r = max(1, int(np.ceil(cfg.subset_margin_kf)))
    c = np.concatenate([[0], np.cumsum(held)])
    lo = np.clip(np.arange(m) - r, 0, m)
    hi = np.clip(np.arange(m) + r + 1, 0, m)
    window = np.flatnonzero(c[hi] - c[lo] > 0)
    if window.size + cfg.subset_random >= m // 2:
        return None, None
    random_part = rng.choice(m, size=cfg.subset_random, replace=False)
    subset = np.union1d(window, random_part)
    return subset, random_part


def update(
    state: FilterState,
    particles: np.ndarray,
    z_full: np.ndarray,
    t_s: float,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
) -> tuple[FilterState, Update]:
    """Weight the predicted particles by the observation, estimate, resample, inject."""
    n = particles.shape[0]
    ll = log_likelihood(particles[:, 0], z_full, model, cfg)
    log_w = pf.log_normalize(state.log_w + ll)
    # AMCL's averages of the mean likelihood (linear), normalised to the best possible (1 + ε).
    w_avg = float(np.mean(np.exp(ll))) / (1.0 + cfg.likelihood_floor)
    w_slow = (
        w_avg if state.w_slow == 0.0 else state.w_slow + cfg.alpha_slow * (w_avg - state.w_slow)
    )
    w_fast = (
        w_avg if state.w_fast == 0.0 else state.w_fast + cfg.alpha_fast * (w_avg - state.w_fast)
    )

    log_w_updated = log_w
    estimate, spread, mass = _estimate(particles[:, 0], log_w, model, cfg)
    converged = mass >= cfg.converged_mass
    ess = pf.effective_sample_size(log_w)

    resampled = ess < cfg.resample_ess_fraction * n
    injected = 0
    new_particles = particles
    if resampled:
        idx = pf.systematic_resample(log_w, rng)
        new_particles = particles[idx]
        if cfg.resample_speed_jitter_log > 0:
            # Copies of a particle (not the first) try a slightly different speed: free
            # diversity, since the first copy keeps the hypothesis as it was.
            dup = np.zeros(n, dtype=bool)
            dup[1:] = idx[1:] == idx[:-1]  # systematic resampling returns sorted indices
            n_dup = int(np.count_nonzero(dup))
            if n_dup:
                new_particles = new_particles.copy()
                v_map = model.nominal_speed_mps
                v = new_particles[dup, 1] * np.exp(
                    rng.normal(0.0, cfg.resample_speed_jitter_log, n_dup)
                )
                new_particles[dup, 1] = np.clip(
                    v, cfg.speed_min_rel * v_map, cfg.speed_max_rel * v_map
                )
        inject_frac = min(cfg.max_inject_fraction, max(0.0, 1.0 - w_fast / max(w_slow, 1e-300)))
        injected = int(np.floor(inject_frac * n))
        if injected > 0:
            slots = rng.choice(n, size=injected, replace=False)
            new_particles = new_particles.copy()
            new_particles[slots] = _uniform_particles(injected, model, cfg, rng)
        log_w = np.full(n, -np.log(n))
    new_state = replace(
        state,
        particles=new_particles,
        log_w=log_w,
        w_slow=w_slow,
        w_fast=w_fast,
        converged=bool(converged),
        t_s=t_s,
    )
    return new_state, Update(
        estimate_s_m=estimate,
        spread_m=spread,
        ess=ess,
        resampled=bool(resampled),
        injected=injected,
        converged=bool(converged),
        mean_likelihood=w_avg,
        log_w=log_w_updated,
    )


def _estimate(
    s: np.ndarray, log_w: np.ndarray, model: RouteModel, cfg: RouteFilterConfig
) -> tuple[float, float, float]:
    """Mode-seeking estimate: the weighted mean inside the heaviest window.

    Returns ``(estimate_s_m, spread_m, mass)``: spread is the weighted standard deviation
    of the particles around the estimate within the window's neighbourhood (±5 radii), mass
    the weight within ``converged_radius_kf`` spacings of the estimate.
    """
    w = pf.normalized_weights(log_w)
    radius = cfg.converged_radius_kf * model.keyframe_spacing_m
    n_bins = max(8, int(np.ceil((model.end_m - model.start_m) / radius)))
    width = (model.end_m + 1e-9 - model.start_m) / n_bins
    bins = np.clip(((s - model.start_m) / width).astype(np.int64), 0, n_bins - 1)
    hist = np.bincount(bins, weights=w, minlength=n_bins)
    edges = model.start_m + width * np.arange(n_bins + 1)
    # Heaviest pair of adjacent bins (a window of 2 radii), then refine with the weighted mean.
    pair = hist[:-1] + hist[1:] if n_bins > 1 else hist
    b = int(np.argmax(pair))
    lo, hi = edges[b], edges[min(b + 2, n_bins)]
    inside = (s >= lo) & (s <= hi)
    centre = float(np.sum(w[inside] * s[inside]) / max(np.sum(w[inside]), 1e-300))
    near = np.abs(s - centre) <= radius
    if np.sum(w[near]) > 0:
        centre = float(np.sum(w[near] * s[near]) / np.sum(w[near]))
    near = np.abs(s - centre) <= radius
    mass = float(np.sum(w[near]))
    hood = np.abs(s - centre) <= 5 * radius
    wh = w[hood]
    spread = float(np.sqrt(np.sum(wh * (s[hood] - centre) ** 2) / max(np.sum(wh), 1e-300)))
    if mass < 0.5:  # multi-modal: report the global spread
        _mean, std = pf.weighted_mean_std(s, log_w)
        spread = max(spread, std)
    return centre, spread, mass
