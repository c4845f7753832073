"""The route filter's values: its configuration, its model of the route, its state between
steps and what one update did (:mod:`vizloc.route.filter` steps them)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from vizloc.errors import ConfigError

STATES = ("searching", "localized", "lost")


@dataclass(frozen=True)
class RouteFilterConfig:
    """Parameters of the route particle filter (speeds relative to the map drive's ``v_map``).

    n_particles: number of particles N (``particles`` in files written before is still read).
    speed_max_rel: bound on ``|v|``, as a multiple of ``v_map``.
    speed_prior_min_rel, speed_prior_max_rel: the initial ``|v|`` is log-uniform in this range
        (multiples of ``v_map``).
    reverse_fraction: share of the initial (and uniformly injected) particles driving the
        route backwards.
    speed_noise_rel: σ_v of the additive speed random walk, multiples of ``v_map`` per √s.
    speed_noise_log: σ_log of the multiplicative speed random walk, per √s.
    speed_jump_rate, speed_jump_rel: a particle's speed also jumps by ``N(0, σ_jump²)``
        (``speed_jump_rel`` multiples of ``v_map``) with probability ``rate · dt`` per step: a
        heavy tail in the motion model, so a stop or a sudden change of pace is followed.
    resample_speed_jitter_log: at resampling, the second and later copies of a particle get
        their speed multiplied by ``exp(N(0, σ²))``.
    speed_min_rel: the least ``|v|`` of a hypothesis (multiples of ``v_map``) in a step of a
        moving camera: where the stop logic holds the steps of a standing one (the ``combined``
        scorer, ``stop_max_change`` > 0; :mod:`vizloc.route.stops`), a step it did not hold
        shows the vehicle moving, so slower speeds are lifted to it (their direction kept) and
        a sequence match implying less gives no speed candidate. Not applied with an odometry
        speed or without the stop logic; 0 = off.
    keyframe_mean_alpha, keyframe_mean_min_count: each key frame's running mean score over the
        query frames that scored it as background (every key frame when a step scores the
        whole map, only the random sample once localized) is subtracted from its K once it
        has this many samples (exponential, rate α, plain mean for the first 1/α): a key frame
        that matches everything (sky, fog, a blank wall) stops attracting the particles.
    position_noise_kf: σ_s, in key-frame spacings per √s.
    odometry_noise_rel: σ of an odometry speed, multiples of ``v_map``.
    likelihood_lambda: λ, sharpness of the likelihood in standard scores, after the first fix.
    search_lambda, search_lambda_steps: λ over the first ``search_lambda_steps`` steps of
        the search for the first fix: the particles gather on a hypothesis the frames agree on
        in fewer frames, so a query that starts on the map is found sooner. A search that has
        found nothing in that many frames may well be off the map, where the sharper λ would
        turn look-alike sequences into fixes, so it goes on at ``likelihood_lambda``; after
        the first fix the gentler λ keeps a mode through chance matches, also while ``lost``
        (a mode coasting through a featureless stretch). ``search_lambda`` 0 =
        ``likelihood_lambda`` throughout.
    likelihood_floor: ε, the floor of every particle's likelihood.
    resample_ess_fraction: resample when ESS < this · N.
    alpha_slow, alpha_fast: AMCL averaging rates of the mean likelihood.
    inject_min_fraction, max_inject_fraction: bounds of the share of particles re-drawn per step.
    top_inject: best-matching key frames the data-driven half of the injection draws from.
    speed_history: past frames whose best matches give an injected particle its speed.
    inject_speed_jitter_kf: that speed comes from two matches ``Δt`` apart, each uncertain by
        about a key-frame spacing; the injected particle's speed gets ``N(0, σ²)`` added,
        ``σ = inject_speed_jitter_kf · spacing / Δt``, so the right speed is among the
        hypotheses even when the low motion noise would take long to find it.
    inject_speed_sigma_log, inject_speed_floor: after a fix, the data-driven half of the
        injection keeps the speed of the mode (the vehicle's speed does not change when the
        filter finds it elsewhere): a sequence match is drawn with probability ∝
        ``exp(-½ (ln(|v| / |v_mode|) / σ)²) + floor`` (the first term 0 in the other
        direction), and a best match without one takes ``v_mode · exp(N(0, σ²))``;
        ``inject_speed_sigma_log`` 0 = off (the matches uniformly, the prior's speeds).
    outside_margin_kf: how far beyond the map's ends (key-frame spacings) a particle lives on.
    converged_radius_kf: radius of the mode's neighbourhood, key-frame spacings.
    converged_mass: weight that must lie in it for ``localized``.
    fit_min_z: mean z at the estimate over the agreement window needed for ``localized``.
    fit_now_min_z: and z at the estimate in this frame (a kidnap shows at once).
    relocalize_now_min_z: once a fix was lost, z at the estimate in this frame needed to be
        ``localized`` again (never less than ``fit_now_min_z``): the window's mean fit still
        holds the frames from before a kidnap, and the old place's mode is not taken back on
        their word while this frame matches elsewhere.
    agree_frames: steps in the agreement window (1 = the current step only).
    agree_radius_kf: tolerance of the agreement test, key-frame spacings.
    informative_competitors: when more key frames than this match a frame about as well as
        its best match (within ``competitor_margin_z``), the frame's weight ω falls in
        proportion (0 = off).
    competitor_margin_z: that margin, in standard scores.
    observation_weight_min: the floor of ω. ω scales λ and the share of injected particles,
        so a mode coasts on its motion model through frames that tell little.
    bland_texture_rel, bland_power: a map stretch of little texture (snow, fog, a plain) tells
        little about where a query is, even when the query frame is distinct: once the filter
        has a mode, ω is also scaled by ``min(1, t / bland_texture_rel)^bland_power`` for
        ``t`` the mean texture of the key frames around the last estimate, relative to the
        map's median key frame (:func:`~vizloc.route.observation.map_informativeness`;
        ``bland_power`` 0 = off, and maps without texture figures are not scaled).
    alternative_z, alternative_steps: a sequence match elsewhere that outscores the mode — a
        three-frame match (as the injection's) whose key frame's z is at least
        ``alternative_z`` and that much above every key frame near the last estimate — on
        ``alternative_steps`` steps in a row, after a fix, lifts the map's bland factor and
        injects ``max_inject_fraction`` of the particles: the vehicle was carried elsewhere (a
        kidnap), and the old place's plainness is no reason to doubt the new one. Not where the
        factor is at its floor (a snowed-in plain, where chance sequences score so);
        ``alternative_steps`` 0 = off.
    alternative_hold: and so on up to this many more steps while the filter stays ``lost``
        (the new place's next frames may match weakly for a while).
    stop_max_change, stop_map_min_change: a query frame that differs from the last frame the
        filter moved on by less than ``stop_max_change`` (1 − the NCC of their descriptors)
        shows a vehicle standing still: where the map moves on (its key frames around the
        estimate differ from their neighbours by at least ``stop_map_min_change``), the step
        holds the filter where it is, its clock stopped (:mod:`vizloc.route.stops`);
        ``stop_max_change`` 0 = off.
    novelty_change: a frame that differs from the last one the filter moved on by less than
        this (1 − the NCC of their descriptors, as ``stop_max_change`` measures it) repeats most
        of that frame's evidence: ω is scaled by the change over ``novelty_change``. A train
        creeping into a station sends near-copies of one picture, and a chance match of it
        would otherwise be counted again with every copy, until it looked like a place;
        0 = off. Only with a scorer that tells stops (``combined``).
    novelty_typical_rel, novelty_history: before the first fix, the novelty's scale is at
        least ``novelty_typical_rel`` times the median change of the last ``novelty_history``
        frames the filter moved on (from 8 of them on): a train slowing into a station sends
        frames a tenth as new as its usual ones, though above ``novelty_change``, and a chance
        match of them would otherwise build a fix off the map. A query that is slow
        throughout keeps its own slow frames in full. 0 = off.
    subset_margin_kf: once localized, score key frames within the particle range ± this margin.
    subset_random: and this many random key frames besides.
    top_k: best-matching key frames recorded per step.
    """

    RENAMED: ClassVar[dict[str, str]] = {"particles": "n_particles"}

    n_particles: int = 2000
    speed_max_rel: float = 5.0
    speed_prior_min_rel: float = 0.3
    speed_prior_max_rel: float = 4.0
    reverse_fraction: float = 0.5
    speed_noise_rel: float = 0.005
    speed_noise_log: float = 0.005
    speed_jump_rate: float = 0.02
    speed_jump_rel: float = 0.5
    resample_speed_jitter_log: float = 0.05
    speed_min_rel: float = 0.1
    keyframe_mean_alpha: float = 0.03
    keyframe_mean_min_count: int = 5
    position_noise_kf: float = 0.15
    odometry_noise_rel: float = 0.05
    likelihood_lambda: float = 0.3
    search_lambda: float = 0.5
    search_lambda_steps: int = 20
    likelihood_floor: float = 1e-3
    resample_ess_fraction: float = 0.5
    alpha_slow: float = 0.02
    alpha_fast: float = 0.3
    inject_min_fraction: float = 0.05
    max_inject_fraction: float = 0.2
    top_inject: int = 10
    speed_history: int = 3
    inject_speed_jitter_kf: float = 0.2
    inject_speed_sigma_log: float = 0.2
    inject_speed_floor: float = 0.05
    outside_margin_kf: float = 5.0
    converged_radius_kf: float = 3.0
    converged_mass: float = 0.6
    fit_min_z: float = 2.0
    fit_now_min_z: float = 0.5
    relocalize_now_min_z: float = 2.0
    agree_frames: int = 5
    agree_radius_kf: float = 3.0
    informative_competitors: float = 60.0
    competitor_margin_z: float = 2.0
    observation_weight_min: float = 0.05
    bland_texture_rel: float = 1.2
    bland_power: float = 4.0
    alternative_z: float = 3.0
    alternative_steps: int = 2
    alternative_hold: int = 5
    stop_max_change: float = 0.006
    stop_map_min_change: float = 0.05
    novelty_change: float = 0.015
    novelty_typical_rel: float = 0.25
    novelty_history: int = 32
    subset_margin_kf: float = 10.0
    subset_random: int = 64
    top_k: int = 5

    def validate(self) -> None:
        checks = [
            ("n_particles", 10 <= self.n_particles <= 1_000_000, "must be in [10, 1e6]"),
            ("speed_max_rel", self.speed_max_rel > 0, "must be > 0"),
            (
                "speed_prior_min_rel",
                0 < self.speed_prior_min_rel <= self.speed_prior_max_rel,
                "need 0 < speed_prior_min_rel <= speed_prior_max_rel",
            ),
            (
                "speed_prior_max_rel",
                self.speed_prior_max_rel <= self.speed_max_rel,
                "must be <= speed_max_rel",
            ),
            (
                "speed_min_rel",
                0 <= self.speed_min_rel <= self.speed_prior_min_rel,
                "must be in [0, speed_prior_min_rel]",
            ),
            ("reverse_fraction", 0 <= self.reverse_fraction <= 1, "must be in [0, 1]"),
            ("speed_noise_rel", self.speed_noise_rel >= 0, "must be >= 0"),
            ("speed_noise_log", self.speed_noise_log >= 0, "must be >= 0"),
            ("speed_jump_rate", 0 <= self.speed_jump_rate <= 1, "must be in [0, 1]"),
            ("speed_jump_rel", self.speed_jump_rel >= 0, "must be >= 0"),
            ("position_noise_kf", self.position_noise_kf >= 0, "must be >= 0"),
            ("odometry_noise_rel", self.odometry_noise_rel >= 0, "must be >= 0"),
            ("likelihood_lambda", self.likelihood_lambda > 0, "must be > 0"),
            ("search_lambda", self.search_lambda >= 0, "must be >= 0"),
            ("search_lambda_steps", self.search_lambda_steps >= 0, "must be >= 0"),
            ("likelihood_floor", 0 < self.likelihood_floor < 1, "must be in (0, 1)"),
            ("resample_ess_fraction", 0 < self.resample_ess_fraction <= 1, "must be in (0, 1]"),
            ("alpha_slow", 0 < self.alpha_slow < self.alpha_fast <= 1, "need 0 < slow < fast ≤ 1"),
            ("max_inject_fraction", 0 <= self.max_inject_fraction <= 1, "must be in [0, 1]"),
            (
                "inject_min_fraction",
                0 <= self.inject_min_fraction <= self.max_inject_fraction,
                "must be in [0, max_inject_fraction]",
            ),
            ("top_inject", self.top_inject >= 1, "must be >= 1"),
            ("inject_speed_sigma_log", self.inject_speed_sigma_log >= 0, "must be >= 0"),
            ("inject_speed_floor", self.inject_speed_floor > 0, "must be > 0"),
            ("alternative_z", self.alternative_z > 0, "must be > 0"),
            ("alternative_steps", self.alternative_steps >= 0, "must be >= 0"),
            ("alternative_hold", self.alternative_hold >= 0, "must be >= 0"),
            ("speed_history", self.speed_history >= 1, "must be >= 1"),
            ("outside_margin_kf", self.outside_margin_kf >= 0, "must be >= 0"),
            ("converged_mass", 0 < self.converged_mass <= 1, "must be in (0, 1]"),
            ("converged_radius_kf", self.converged_radius_kf > 0, "must be > 0"),
            ("relocalize_now_min_z", self.relocalize_now_min_z >= 0, "must be >= 0"),
            ("agree_frames", self.agree_frames >= 1, "must be >= 1"),
            ("agree_radius_kf", self.agree_radius_kf > 0, "must be > 0"),
            ("subset_random", self.subset_random >= 8, "must be >= 8"),
            ("top_k", self.top_k >= 1, "must be >= 1"),
            ("keyframe_mean_alpha", 0 <= self.keyframe_mean_alpha <= 1, "must be in [0, 1]"),
            ("keyframe_mean_min_count", self.keyframe_mean_min_count >= 0, "must be >= 0"),
            ("informative_competitors", self.informative_competitors >= 0, "must be >= 0"),
            ("competitor_margin_z", self.competitor_margin_z > 0, "must be > 0"),
            (
                "observation_weight_min",
                0 < self.observation_weight_min <= 1,
                "must be in (0, 1]",
            ),
            ("bland_texture_rel", self.bland_texture_rel > 0, "must be > 0"),
            ("bland_power", 0 <= self.bland_power <= 100, "must be in [0, 100]"),
            ("stop_max_change", 0 <= self.stop_max_change < 1, "must be in [0, 1)"),
            ("stop_map_min_change", 0 <= self.stop_map_min_change <= 2, "must be in [0, 2]"),
            ("novelty_change", 0 <= self.novelty_change < 1, "must be in [0, 1)"),
            ("novelty_typical_rel", 0 <= self.novelty_typical_rel <= 1, "must be in [0, 1]"),
            ("novelty_history", self.novelty_history >= 1, "must be >= 1"),
            ("resample_speed_jitter_log", self.resample_speed_jitter_log >= 0, "must be >= 0"),
            ("inject_speed_jitter_kf", self.inject_speed_jitter_kf >= 0, "must be >= 0"),
        ]
        for name, ok, msg in checks:
            if not ok:
                raise ConfigError(name, f"{msg} (got {getattr(self, name)})")


@dataclass(frozen=True)
class RouteModel:
    """What the filter knows of the map: key-frame arc lengths, the drive's speed and how much
    texture each key frame shows."""

    keyframe_s_m: np.ndarray  # (M,) increasing
    nominal_speed_mps: float
    keyframe_spacing_m: float
    # (M,) each key frame's texture score over the map's median (None: the map has none)
    keyframe_texture_rel: np.ndarray | None = None
    # (M,) how much each key frame's descriptor differs from its successor's (the last key
    # frame: from its predecessor's), 1 − NCC (None: not known; :mod:`vizloc.route.stops`)
    keyframe_change: np.ndarray | None = None

    @property
    def start_m(self) -> float:
        return float(self.keyframe_s_m[0])

    @property
    def end_m(self) -> float:
        return float(self.keyframe_s_m[-1])


@dataclass(frozen=True)
class FilterState:
    """The filter between steps. Arrays are never modified in place after construction.

    recent: ``(agree_frames, 3)`` rows ``(t_s, estimate_s_m, z at the estimate)`` of the last
        steps, oldest first, NaN before the first ones.
    recent_top: ``(speed_history, 1 + top_inject)`` rows ``(t_s, s_m of the best matches…)``
        of the last frames, oldest first, NaN where unknown.
    """

    particles: np.ndarray  # (N, 2) float64: s_m, v_mps (signed)
    log_w: np.ndarray  # (N,) float64, normalised
    w_slow: float
    w_fast: float
    converged: bool  # True exactly when ``localization == "localized"``
    t_s: float | None  # time of the last processed frame
    kf_mean: np.ndarray | None = None  # (M,) running mean K of each key frame
    kf_count: np.ndarray | None = None  # (M,) how many query frames scored it
    localization: str = "searching"
    recent: np.ndarray | None = None
    recent_top: np.ndarray | None = None
    # the descriptor of the last frame the filter moved on, zero-mean and unit-norm
    # (:func:`~vizloc.route.stops.unit`): where a stop started
    last_query: np.ndarray | None = None
    # the changes (1 − NCC) of the last frames the filter moved on, oldest first, NaN before
    recent_changes: np.ndarray | None = None
    # the end of the map the vehicle left it through and has not been localized since: -1 its
    # start, +1 its end, 0 none (:func:`~vizloc.route.estimate.left_map_after`)
    left_map: int = 0
    # steps in a row on which a sequence match elsewhere outscored the mode (:func:`update`)
    alternative_steps: int = 0
    # steps of the search for the first fix so far (:func:`update`)
    search_steps: int = 0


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
    localization: str = "searching"
    outside_map: bool = False
    mass: float = 0.0
    fit_z: float = float("nan")
    speed_mps: float = 0.0
    weight: float = 1.0
