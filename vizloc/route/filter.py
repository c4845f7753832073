"""Visual localization along a mapped route with a particle filter (Schlachtman 2010, §3.2.8).

State of particle i: arc length along the mapped route ``s_m`` and a **signed** speed
``v_mps`` (negative = the route driven backwards). The map covers ``[s_0, s_L]``; a particle
may stand up to ``outside_margin_kf`` key-frame spacings beyond either end ("outside the map":
it sees no key frame) and is re-drawn from the injection proposal once it goes further, so the
route's ends are not sinks.

Initialisation (global, no position prior): ``s ~ U[s_0, s_L]``; direction ``±1`` with
probability ``1 - reverse_fraction`` / ``reverse_fraction``; ``|v| = v_map · exp(U[ln a, ln b])``
(log-uniform between ``speed_prior_min_rel`` and ``speed_prior_max_rel`` times ``v_map``, the
reference drive's median speed).

Motion (noisy constant speed, or an odometry speed when one is given)::

    v' = v · exp(N(0, σ_log² dt)) + N(0, σ_v² dt) [+ N(0, σ_jump²) with probability r·dt]
    |v'| ≤ v_max                                    (or v' = ±v_odo + N(0, σ_odo²))
    s' = s + v' dt + N(0, σ_s² dt)

The additive part lets a particle slow to a stop and turn; the multiplicative part lets a fast
one change speed at the same relative rate as a slow one. Where the stop logic holds the steps
of a standing camera (:mod:`vizloc.route.stops`), a step it did not hold shows the camera
moving, and then ``|v'| ≥ v_min = speed_min_rel · v_map`` (the direction kept): a hypothesis
that stands on one key frame — three frames best matched by the same bland key frame — does not
explain a camera that moves.

Observation: the scorer's K(t) over the scored key frames is standardised against the
background — ``z_j = (K_j - median) / (1.4826 MAD)`` of the randomly sampled (or all) key
frames — then interpolated at each particle's arc length (``z = 0``, the background, outside
the map). The likelihood is bounded below so a single bad frame cannot kill every particle::

    L_i = exp(ω λ (z(s_i) - z_max)) + ε

λ is ``search_lambda`` over the first ``search_lambda_steps`` steps of the search for the
first fix, so a query that starts on the map is found in fewer frames, and the gentler
``likelihood_lambda`` otherwise: a long search may be off the map, where a sharper λ turns
look-alike sequences into fixes, and after the fix a mode holds through chance matches (also
while lost: a mode coasting through a featureless stretch).

ω ∈ (0, 1] is how much the frame tells: ``√(n₀ / n)`` (at most 1) when ``n`` key frames of the
map (counted on the random sample once localized) match it within ``competitor_margin_z`` of
its best match. A featureless frame (a snowed-in plain, fog) that matches hundreds of places
moves the weights little and brings few new hypotheses, so the mode coasts on its motion
model instead of dissolving into chance matches. Once the filter has a mode, ω is also scaled
by how much texture the map shows around the last estimate
(:func:`~vizloc.route.observation.map_informativeness`): where the *map* is bland (a winter
map's snowed-in plain), even a distinct query frame scores low at its true key frame, and
that is no evidence against the mode. Unless the vehicle was carried elsewhere: when a
three-frame sequence match ends at a key frame that scores ``alternative_z`` above every key
frame near the mode (and at least that), on ``alternative_steps`` steps in a row, ω is not
scaled by the map's texture and the most particles are injected, and so for up to
``alternative_hold`` more steps while the filter stays lost
(:func:`~vizloc.route.hypotheses.alternative_run`; not where the texture factor is at its
floor, where chance sequences score so). Weights are kept in log space. Resampling is
systematic, when ESS < ``resample_ess_fraction``·N.

Injection (sensor resetting, Lenser & Veloso 2000, with AMCL's ``w_slow``/``w_fast`` of Thrun
et al., Probabilistic Robotics, Table 8.3): every step a fraction
``clip(1 - w_fast / w_slow, inject_min_fraction, max_inject_fraction)`` of the particles (drawn
at random) is replaced by new hypotheses: half uniform over the route, half data-driven. Those
start at a best match of this frame (one of ``top_inject``) with the speed that a best match of
an earlier frame implies, kept only when a third of the last ``speed_history`` frames confirms
it (a three-frame sequence match, in either direction and at any speed), give or take
``inject_speed_jitter_kf`` key-frame spacings over the two matches' Δt (each match is
uncertain by about a spacing); without such a sequence, at the best matches with a prior
speed. After a fix, the data-driven half keeps the mode's speed: the sequence matches are drawn
by how well their speed agrees with it (``inject_speed_sigma_log``, ``inject_speed_floor``),
and a best match without one takes it, since a vehicle the filter finds elsewhere (a kidnap)
drives on at the speed it had. The share is multiplied by the frame's ω (above). New particles
take the mean weight.

Localization state, from evidence that differs on and off the map (not from the spread alone):

* ``mass``: the weight within ``converged_radius_kf`` spacings of the estimate;
* ``fit``: the mean over the last ``agree_frames`` steps of z at the estimate — how far the
  frame's match at the estimate stands out of the background distribution of K;
* ``agree``: over those steps the estimate moved like one vehicle (every past estimate within
  ``agree_radius_kf`` spacings of the straight line through the current estimate at the
  weighted mean speed).

``localized`` when ``mass ≥ converged_mass``, ``fit ≥ fit_min_z``, this frame's z at the
estimate ``≥ fit_now_min_z`` (``≥ relocalize_now_min_z`` once the fix was lost), the steps agree
and the estimate is on the map; otherwise ``searching`` before the first fix and ``lost`` after
one.
``outside_map`` says the vehicle is beyond one of the map's ends: the estimate lies there, or,
after a fix, the estimate left the map through that end and the filter has not been
``localized`` since (the step then reports the estimate while it is beyond the end, else the
end itself: the particles that followed the vehicle are re-drawn once past the margin).

The estimate is the weighted mean of the heaviest window of particles; before the first fix,
while that window holds less than 0.2 of the weight (``own_mode_mass``: more on a map of
fewer than ~50 key frames), it is this frame's best match instead (the particles are then
mostly the uniform prior, and the posterior about the likelihood).

Once localized, only the key frames under the particles (plus a random sample that keeps the
background statistics honest) are scored, so the cost per frame stops growing with the map.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vizloc import pf
from vizloc.route.estimate import (
    estimate_mode,
    left_map_after,
    margin_m,
    reported_position,
    side_of_map,
    top_matches,
)
from vizloc.route.filter_types import STATES, FilterState, RouteFilterConfig, RouteModel, Update
from vizloc.route.hypotheses import (
    alternative_run,
    injected_particles,
    speed_candidates,
    uniform_particles,
)
from vizloc.route.observation import (
    clean_z,
    competitors,
    keyframe_normalise,
    keyframes_to_score,
    log_likelihood,
    map_informativeness,
    observation_weight,
    standard_scores,
    z_at,
)

__all__ = [
    "STATES",
    "FilterState",
    "RouteFilterConfig",
    "RouteModel",
    "Update",
    "clean_z",
    "competitors",
    "init_state",
    "keyframe_normalise",
    "keyframes_to_score",
    "log_likelihood",
    "observation_weight",
    "predict",
    "standard_scores",
    "update",
    "z_at",
]


def init_state(model: RouteModel, cfg: RouteFilterConfig, rng: np.random.Generator) -> FilterState:
    """Global initialisation: particles uniform over the whole route, both directions."""
    cfg.validate()
    n = cfg.n_particles
    m = model.keyframe_s_m.shape[0]
    return FilterState(
        particles=uniform_particles(n, model, cfg, rng),
        log_w=np.full(n, -np.log(n)),
        w_slow=0.0,
        w_fast=0.0,
        converged=False,
        t_s=None,
        kf_mean=np.zeros(m),
        kf_count=np.zeros(m, dtype=np.int64),
        localization="searching",
        recent=np.full((cfg.agree_frames, 3), np.nan),
        recent_top=np.full((cfg.speed_history, 1 + cfg.top_inject), np.nan),
    )


def predict(
    state: FilterState,
    dt_s: float,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
    odometry_speed_mps: float | None = None,
    moving: bool = False,
) -> np.ndarray:
    """Motion model: the propagated particles ``(N, 2)`` (a new array).

    Particles that end up more than ``outside_margin_kf`` spacings beyond an end of the map are
    re-drawn uniformly over the route (they are no hypothesis about the map any more); with an
    odometry speed, at that speed in the direction they are drawn with. ``moving``: the frame
    shows the camera moving (the stop logic did not hold the step), so without an odometry
    speed no particle is slower than ``speed_min_rel`` (its direction kept).
    """
    v_map = model.nominal_speed_mps
    n = state.particles.shape[0]
    dt = max(float(dt_s), 0.0)
    s = state.particles[:, 0]
    v = state.particles[:, 1]
    if odometry_speed_mps is not None:
        v_new = _odometry_speeds(v, odometry_speed_mps, v_map, cfg, rng)
    else:
        root_dt = np.sqrt(dt)
        v_new = v * np.exp(rng.normal(0.0, cfg.speed_noise_log * root_dt, n)) + rng.normal(
            0.0, cfg.speed_noise_rel * v_map * root_dt, n
        )
        jump = rng.random(n) < min(1.0, cfg.speed_jump_rate * dt)
        v_new = v_new + jump * rng.normal(0.0, cfg.speed_jump_rel * v_map, n)
    v_max = cfg.speed_max_rel * v_map
    v_new = np.clip(v_new, -v_max, v_max)
    if moving and odometry_speed_mps is None and cfg.speed_min_rel > 0:
        v_min = cfg.speed_min_rel * v_map
        v_new = np.where(np.abs(v_new) < v_min, np.where(v_new < 0, -v_min, v_min), v_new)
    sigma_s = cfg.position_noise_kf * model.keyframe_spacing_m * np.sqrt(dt)
    s_new = s + v_new * dt + rng.normal(0.0, 1.0, n) * sigma_s
    margin = margin_m(model, cfg)
    gone = (s_new < model.start_m - margin) | (s_new > model.end_m + margin)
    out = np.stack([s_new, v_new], axis=1)
    n_gone = int(np.count_nonzero(gone))
    if n_gone:
        fresh = uniform_particles(n_gone, model, cfg, rng)
        if odometry_speed_mps is not None:
            # a fresh hypothesis is about the place only: it drives at the odometry's speed
            # like every other particle, in the direction it was drawn with
            speeds = _odometry_speeds(fresh[:, 1], odometry_speed_mps, v_map, cfg, rng)
            fresh[:, 1] = np.clip(speeds, -v_max, v_max)
        out[gone] = fresh
    return out


def _odometry_speeds(
    v: np.ndarray,
    odometry_speed_mps: float,
    v_map: float,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """The odometry's speed with its noise, in each particle's direction (0 is forwards)."""
    direction = np.where(v < 0, -1.0, 1.0)
    return direction * abs(odometry_speed_mps) + rng.normal(
        0.0, cfg.odometry_noise_rel * v_map, v.size
    )


def _shifted(rows: np.ndarray | None, new: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``rows`` with its oldest row dropped and ``new`` appended (NaN-padded to ``shape``)."""
    base = np.full(shape, np.nan) if rows is None or rows.shape != shape else rows
    row = np.full(shape[1], np.nan)
    row[: min(new.size, shape[1])] = new[: shape[1]]
    return np.vstack([base[1:], row[None, :]])


def _localization(
    previous: str,
    mass: float,
    outside: bool,
    recent: np.ndarray,
    speed_mps: float,
    model: RouteModel,
    cfg: RouteFilterConfig,
) -> tuple[str, float]:
    """``(state, fit_z)`` from the mode's mass and the last steps' estimates and fits."""
    fit_z = float(np.mean(recent[:, 2])) if np.isfinite(recent[:, 2]).all() else float("nan")
    t_now, s_now = recent[-1, 0], recent[-1, 1]
    line = s_now - speed_mps * (t_now - recent[:, 0])
    agree = bool(
        np.all(np.abs(recent[:, 1] - line) <= cfg.agree_radius_kf * model.keyframe_spacing_m)
    )
    ok = mass >= cfg.converged_mass and not outside and agree and fit_z >= cfg.fit_min_z
    now_min_z = cfg.fit_now_min_z
    if previous == "lost":  # back to localized on this frame's word, not only the window's
        now_min_z = max(now_min_z, cfg.relocalize_now_min_z)
    ok = ok and bool(recent[-1, 2] >= now_min_z)
    if ok:
        return "localized", fit_z
    return ("searching" if previous == "searching" else "lost"), fit_z


def update(
    state: FilterState,
    particles: np.ndarray,
    z_full: np.ndarray,
    t_s: float,
    model: RouteModel,
    cfg: RouteFilterConfig,
    rng: np.random.Generator,
    sampled: np.ndarray | None = None,
    moving: bool = False,
    novelty: float = 1.0,
) -> tuple[FilterState, Update]:
    """Weight the predicted particles by the observation, estimate, classify, resample, inject.

    ``sampled``: the key frames scored as a random sample of the map (None: all were scored),
    from which the frame's weight ω is estimated
    (:func:`~vizloc.route.observation.observation_weight`). ``moving``: the frame shows the
    camera moving (:func:`predict`), so no new hypothesis is slower than ``speed_min_rel``.
    ``novelty``: the share of the frame that is new since the last one the filter moved on
    (``RouteFilterConfig.novelty_change``); it scales ω.
    """
    n = particles.shape[0]
    searching = state.localization == "searching"
    if cfg.search_lambda > 0 and searching and state.search_steps < cfg.search_lambda_steps:
        # the first frames of the search: the sharper likelihood finds a fix sooner
        cfg = replace(cfg, likelihood_lambda=cfg.search_lambda)
    z_clean = clean_z(z_full)
    weight = observation_weight(competitors(z_full, sampled, cfg.competitor_margin_z), cfg)
    weight = max(cfg.observation_weight_min, weight * novelty)
    top = np.zeros(0, dtype=np.int64) if z_clean is None else top_matches(z_clean, cfg.top_inject)
    min_speed = cfg.speed_min_rel * model.nominal_speed_mps if moving else 0.0
    candidates = speed_candidates(
        model.keyframe_s_m[top], t_s, state.recent_top, model, cfg, min_speed
    )
    alternative = 0  # steps in a row with a sequence match elsewhere outscoring the mode
    carried = False  # for alternative_steps of them: the vehicle was carried elsewhere
    if state.localization != "searching" and state.recent is not None:
        # a mode to keep: does the map show little around it?
        last = float(state.recent[-1, 1])
        informative = map_informativeness(last, model, cfg)
        alternative = alternative_run(
            state.alternative_steps,
            state.localization == "lost",
            informative,
            last,
            z_clean,
            candidates[0],
            model,
            cfg,
        )
        carried = cfg.alternative_steps > 0 and alternative >= cfg.alternative_steps
        if not carried:
            weight = max(cfg.observation_weight_min, weight * informative)
    ll = log_likelihood(particles[:, 0], z_full, model, cfg, weight)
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
    estimate, spread, mass, speed = estimate_mode(particles, log_w, model, cfg)
    outside = side_of_map(estimate, model) != 0
    fit_now = (
        float("nan") if z_clean is None else float(z_at(np.array([estimate]), z_clean, model)[0])
    )
    recent = _shifted(state.recent, np.array([t_s, estimate, fit_now]), (cfg.agree_frames, 3))
    localization, fit_z = _localization(
        state.localization, mass, outside, recent, speed, model, cfg
    )
    converged = localization == "localized"
    ess = pf.effective_sample_size(log_w)
    left_map = left_map_after(state.left_map, state.localization, localization, estimate, model)
    reported, outside_map = reported_position(
        localization, estimate, mass, top, left_map, model, cfg
    )

    resampled = ess < cfg.resample_ess_fraction * n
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
                v_max = cfg.speed_max_rel * model.nominal_speed_mps
                v = new_particles[dup, 1] * np.exp(
                    rng.normal(0.0, cfg.resample_speed_jitter_log, n_dup)
                )
                new_particles[dup, 1] = np.clip(v, -v_max, v_max)
        log_w = np.full(n, -np.log(n))
    inject_frac = float(
        np.clip(
            1.0 - w_fast / max(w_slow, 1e-300), cfg.inject_min_fraction, cfg.max_inject_fraction
        )
    )
    if carried:
        inject_frac = cfg.max_inject_fraction
    # a frame of little evidence (ω < 1) brings proportionally fewer new hypotheses
    injected = int(np.floor(inject_frac * weight * n))
    if injected > 0:
        slots = rng.choice(n, size=injected, replace=False)
        new_particles = new_particles.copy()
        # after a fix, the new hypotheses keep the mode's speed (a kidnap leaves it as it was)
        mode_speed = None if state.localization == "searching" else speed
        new_particles[slots] = injected_particles(
            injected, z_clean, top, candidates, model, cfg, rng, mode_speed
        )
        # a new hypothesis takes the mean weight of the particles (1/N), then all renormalise
        log_w = log_w.copy()
        log_w[slots] = -np.log(n)
        log_w = pf.log_normalize(log_w)
    recent_top = _shifted(
        state.recent_top,
        np.concatenate([[t_s], model.keyframe_s_m[top]]),
        (cfg.speed_history, 1 + cfg.top_inject),
    )
    new_state = replace(
        state,
        particles=new_particles,
        log_w=log_w,
        w_slow=w_slow,
        w_fast=w_fast,
        converged=converged,
        t_s=t_s,
        localization=localization,
        recent=recent,
        recent_top=recent_top,
        left_map=left_map,
        alternative_steps=alternative,
        search_steps=state.search_steps + 1 if searching else state.search_steps,
    )
    return new_state, Update(
        estimate_s_m=reported,
        spread_m=spread,
        ess=ess,
        resampled=bool(resampled),
        injected=injected,
        converged=converged,
        mean_likelihood=w_avg,
        log_w=log_w_updated,
        localization=localization,
        outside_map=outside_map,
        mass=mass,
        fit_z=fit_z,
        speed_mps=speed,
        weight=weight,
    )
