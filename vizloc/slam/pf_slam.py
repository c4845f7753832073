"""Particle-filter SLAM (seed 001, Step 3): predict, correlate, update the map, resample.

One step for scan ``z_t`` with odometry increment ``u_t`` (default configuration):

1. **Predict and correlate**: each particle's noise-free prediction ``m_i = x_i ⊕ u_t`` is
   centred on the best pose of a coarse window, then the scan is correlated with the map's
   likelihood field over a fine ``(dx, dy, dyaw)`` window there (:mod:`vizloc.slam.scan_match`).
2. **Draw and weight**: the particle is drawn from the Gaussian (mean, covariance) of odometry
   prior × scan likelihood over that window and ``log w_i`` grows by the window's evidence (:mod:`vizloc.slam.proposal`; the
   prior's noise is the seed's Gaussian noise on v and ω, :class:`MotionNoise`).
3. **Map update**: the estimate is the weighted mean around the densest particle
   (:func:`mode_estimate`); its pose integrates the scan into the single log-odds grid
   (:mod:`vizloc.slam.grid`).
4. **Resample** (systematic) when ``ESS < resample_ess_fraction · N``; weights become uniform.

With ``loops.enabled`` (default) every few steps the scan is also matched against old scans
where the route comes back (:mod:`vizloc.slam.loops`); an accepted loop that the trajectory
contradicts bends it (a pose graph), redraws the map from the corrected poses and moves the
particles with the estimate before step 3. The step record then carries ``corrected_poses``
(every step's corrected pose so far) and ``loop_step`` (the old step it closed on).

With ``proposal="window_max"`` (the plain window search) steps 1–2 are instead: sample
``x_i ← x_i ⊕ (u_t + ε_i)`` (:func:`vizloc.slam.motion.predict`), move to the window's best
shift (optionally under the translation prior, :func:`motion_penalty`) and add
``β · C_i / 255`` to the log weight; with ``estimate="best"`` the particle of largest weight
is the estimate.

The first scan is integrated at the origin with every particle there. :func:`step` is pure
(the input state is never modified; the grid is a new value each step) and all randomness comes
from the ``rng`` argument, so one seed gives one run, bit for bit. :func:`run` is the generator
over a log (``next()`` is one step).

References: S. Thrun, W. Burgard, D. Fox, *Probabilistic Robotics*, MIT Press 2005, ch. 4, 9,
13; G. Grisetti, C. Stachniss, W. Burgard, IEEE T-RO 23(1), 2007 (the proposal).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from vizloc import pf
from vizloc.errors import ConfigError
from vizloc.slam.grid import GridConfig, GridDelta, OccupancyGrid, empty_grid, integrate_scan
from vizloc.slam.history import History
from vizloc.slam.loops import (
    LoopConfig,
    grid_change,
    moved_rigidly,
    try_close,
)
from vizloc.slam.motion import MotionNoise, between, compose, predict
from vizloc.slam.proposal import propose
from vizloc.slam.scan_match import (
    MatchConfig,
    MatchResult,
    apply_shift,
    correlate,
    field_of,
    scan_points,
    window_distance,
)
from vizloc.slam.types import ScanInput

ESTIMATES = ("best", "mode_mean")
PROPOSALS = ("window_max", "optimal", "optimal_grid")


@dataclass(frozen=True)
class SlamConfig:
    """Filter parameters; ``beta`` is the log weight per unit of normalised correlation.

    ``proposal``: ``"optimal"`` (default) draws each particle from the Gaussian of odometry
    prior × scan likelihood over its window and weights it by the evidence
    (:mod:`vizloc.slam.proposal`); ``"optimal_grid"`` draws it from the window's cells instead;
    ``"window_max"`` (the plain window search) samples the motion noise, moves each particle to its
    window's best shift (``motion_prior`` adds the translation prior there) and weights it by
    that maximum. ``estimate``: ``"mode_mean"`` (default, :func:`mode_estimate`) or ``"best"``
    (the particle of largest weight); the estimate is the pose whose scan enters the map.
    ``coarse_search`` centres each fine window on a coarse, wider one first (``coarse``).
    ``loops``: loop closure (:class:`vizloc.slam.loops.LoopConfig`; ``enabled = false`` is the
    filter alone).
    The defaults were chosen on the Intel raw and CARMEN logs over seeds 0–4 (README).
    """

    RENAMED: ClassVar[dict[str, str]] = {"resample_ess_ratio": "resample_ess_fraction"}

    n_particles: int = 30
    beta: float = 0.5
    resample_ess_fraction: float = 0.5
    match_max_range_m: float = 20.0
    motion: MotionNoise = field(default_factory=lambda: MotionNoise(sigma_yaw_rad=0.025))
    grid: GridConfig = field(default_factory=GridConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    motion_prior: bool = False
    estimate: str = "mode_mean"
    proposal: str = "optimal"
    mode_sigma_xy_m: float = 0.2
    mode_sigma_yaw_rad: float = 0.1
    coarse_search: bool = True
    loops: LoopConfig = field(default_factory=LoopConfig)
    coarse: MatchConfig = field(
        default_factory=lambda: MatchConfig(
            shifts_xy=5,
            step_xy_cells=3,
            shifts_yaw=13,
            step_yaw_rad=0.02,
            sigma_m=0.2,
            beam_stride=2,
        )
    )

    def __post_init__(self) -> None:
        if int(self.n_particles) != self.n_particles or not 1 <= self.n_particles <= 100_000:
            raise ConfigError(
                "n_particles", f"must be an integer in [1, 100000], got {self.n_particles!r}"
            )
        if not np.isfinite(self.beta) or self.beta < 0:
            raise ConfigError("beta", f"must be a finite number ≥ 0, got {self.beta!r}")
        if not 0.0 <= self.resample_ess_fraction <= 1.0:
            raise ConfigError(
                "resample_ess_fraction", f"must be in [0, 1], got {self.resample_ess_fraction!r}"
            )
        if self.proposal not in PROPOSALS:
            raise ConfigError(
                "proposal", f"must be one of {', '.join(PROPOSALS)}, got {self.proposal!r}"
            )
        if self.estimate not in ESTIMATES:
            raise ConfigError(
                "estimate", f"must be one of {', '.join(ESTIMATES)}, got {self.estimate!r}"
            )
        for name in ("mode_sigma_xy_m", "mode_sigma_yaw_rad"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(name, f"must be a finite number > 0, got {v!r}")
        if not np.isfinite(self.match_max_range_m) or self.match_max_range_m <= 0:
            raise ConfigError("match_max_range_m", f"must be > 0, got {self.match_max_range_m!r}")


@dataclass(frozen=True)
class SlamState:
    """Filter state: particles ``(N, 3)``, log weights ``(N,)``, the map, dead reckoning ``(3,)``."""

    particles: np.ndarray
    log_w: np.ndarray
    grid: OccupancyGrid
    dead_reckoning: np.ndarray
    n_steps: int = 0
    history: History | None = None


@dataclass(frozen=True)
class SlamStep:
    """One immutable step record (stored through :class:`vizloc.run.store.RunStore`).

    ``particles`` ``(N, 3)``, ``log_w`` ``(N,)`` normalised, ``best_pose`` / ``dead_reckoning`` /
    ``truth_pose`` ``(3,)`` ``(x_m, y_m, yaw_rad)``, ``grid_delta`` the cells this step changed.
    """

    index: int
    t_s: float
    particles: np.ndarray
    log_w: np.ndarray
    best_index: int
    best_pose: np.ndarray
    dead_reckoning: np.ndarray
    truth_pose: np.ndarray | None
    ess: float
    resampled: bool
    score: float
    n_match_beams: int
    grid_delta: GridDelta
    corrected_poses: np.ndarray | None = None
    loop_step: int = -1

    def to_record(self) -> dict[str, Any]:
        """A RunStore record; the delta's indices are stored as gaps (they compress well)."""
        idx = self.grid_delta.index.astype(np.int64)
        gaps = np.diff(idx, prepend=0).astype(np.int32)
        return {
            "index": self.index,
            "t_s": self.t_s,
            "particles": np.asarray(self.particles, dtype=np.float64),
            "log_w": np.asarray(self.log_w, dtype=np.float64),
            "best_index": self.best_index,
            "best_pose": np.asarray(self.best_pose, dtype=np.float64),
            "dead_reckoning": np.asarray(self.dead_reckoning, dtype=np.float64),
            "truth_pose": None if self.truth_pose is None else [float(v) for v in self.truth_pose],
            "ess": self.ess,
            "resampled": self.resampled,
            "score": self.score,
            "n_match_beams": self.n_match_beams,
            "grid_delta_gaps": gaps,
            "grid_delta_units": self.grid_delta.units.astype(np.int16),
            "grid_shape": list(self.grid_delta.shape),
            "grid_origin_xy_m": list(self.grid_delta.origin_xy_m),
            "grid_grew": self.grid_delta.grew,
            "corrected_poses": None
            if self.corrected_poses is None
            else np.asarray(self.corrected_poses, dtype=np.float64),
            "loop_step": self.loop_step,
        }

    @classmethod
    def from_record(cls, rec: dict[str, Any]) -> SlamStep:
        """Inverse of :meth:`to_record`."""
        index = np.cumsum(np.asarray(rec["grid_delta_gaps"], dtype=np.int64)).astype(np.int32)
        delta = GridDelta(
            index=index,
            units=np.asarray(rec["grid_delta_units"], dtype=np.int16),
            shape=(int(rec["grid_shape"][0]), int(rec["grid_shape"][1])),
            origin_xy_m=(float(rec["grid_origin_xy_m"][0]), float(rec["grid_origin_xy_m"][1])),
            grew=bool(rec["grid_grew"]),
        )
        truth = rec.get("truth_pose")
        corrected = rec.get("corrected_poses")
        return cls(
            index=int(rec["index"]),
            t_s=float(rec["t_s"]),
            particles=np.asarray(rec["particles"]),
            log_w=np.asarray(rec["log_w"]),
            best_index=int(rec["best_index"]),
            best_pose=np.asarray(rec["best_pose"]),
            dead_reckoning=np.asarray(rec["dead_reckoning"]),
            truth_pose=None if truth is None else np.asarray(truth, dtype=np.float64),
            ess=float(rec["ess"]),
            resampled=bool(rec["resampled"]),
            score=float(rec["score"]),
            n_match_beams=int(rec["n_match_beams"]),
            grid_delta=delta,
            corrected_poses=None if corrected is None else np.asarray(corrected, dtype=np.float64),
            loop_step=int(rec.get("loop_step", -1)),
        )


def initial_state(cfg: SlamConfig) -> SlamState:
    """All particles at the origin with equal weights, an unknown grid around it."""
    n = cfg.n_particles
    return SlamState(
        particles=np.zeros((n, 3)),
        log_w=np.full(n, -np.log(n)),
        grid=empty_grid(cfg.grid),
        dead_reckoning=np.zeros(3),
        n_steps=0,
        history=History() if cfg.loops.enabled else None,
    )


MODE_CANDIDATES = 256
MODE_SUPPORT = 4096


def _yaw_diff(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) - b + np.pi) % (2 * np.pi) - np.pi


def mode_estimate(
    particles: np.ndarray, log_w: np.ndarray, sigma_xy_m: float, sigma_yaw_rad: float
) -> tuple[int, np.ndarray]:
    """The particle at the densest place of the weighted cloud and the weighted mean around it.

    Density at particle ``i``: ``D_i = Σ_j w_j exp(−½ d²_ij)`` with
    ``d²_ij = |Δxy|² / σ_xy² + Δyaw² / σ_yaw²``; the mean is over the particles with
    ``d² ≤ 4`` from the densest one, weighted by ``w_j exp(−½ d²)``, yaw averaged as offsets
    from it. Where the scan cannot tell poses apart (a corridor's length), this follows the
    cloud — the odometry — instead of whichever particle is luckiest this step. Above
    :data:`MODE_SUPPORT` particles the density is evaluated at the :data:`MODE_CANDIDATES`
    heaviest ones over the :data:`MODE_SUPPORT` heaviest (memory stays bounded); the mean is
    always over all of them.
    """
    w = pf.normalized_weights(log_w)
    n = particles.shape[0]
    order = np.argsort(-w, kind="stable")
    cand = order[:MODE_CANDIDATES] if n > MODE_SUPPORT else order
    supp = order[:MODE_SUPPORT]

    def dist2(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        dxy = particles[i, None, :2] - particles[None, j, :2]
        dyaw = _yaw_diff(particles[i, None, 2], particles[None, j, 2])
        return (dxy[..., 0] ** 2 + dxy[..., 1] ** 2) / sigma_xy_m**2 + dyaw**2 / sigma_yaw_rad**2

    density = np.exp(-0.5 * dist2(cand, supp)) @ w[supp]
    mode = int(cand[int(np.argmax(density))])
    d2 = dist2(np.array([mode]), np.arange(n))[0]
    near = (d2 <= 4.0) * np.exp(-0.5 * d2) * w
    near = near / near.sum()
    pose = particles[mode].copy()
    pose[:2] = near @ particles[:, :2]
    pose[2] = float(
        _yaw_diff(particles[mode, 2] + near @ _yaw_diff(particles[:, 2], particles[mode, 2]), 0.0)
    )
    return mode, pose


def match_points(scan: ScanInput, cfg: SlamConfig) -> np.ndarray:
    """End points ``(M, 2)``, robot frame, of the valid beams within the matching range (every
    ``match.beam_stride``-th): what a scan is correlated with."""
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    keep = (
        np.asarray(scan.valid, dtype=bool)
        & (r < min(scan.max_range_m, cfg.match_max_range_m))
        & (r > 0)
    )
    return scan_points(r, scan.angles_rad, keep, cfg.match.beam_stride)


def motion_penalty(
    particles: np.ndarray,
    means: np.ndarray,
    increment: np.ndarray,
    cfg: SlamConfig,
    match: MatchConfig,
) -> np.ndarray:
    """Translation prior over each particle's window ``(N, Y, S, S)`` in correlation units.

    For particle ``i`` drawn around the noise-free prediction ``m_i = x_i ⊕ u`` and a window
    shift ``s``: ``(255 / β) · |p_i + s − m_i|²_xy / 2σ_xy²`` with the σ_xy of
    :func:`vizloc.slam.motion.noisy_increments`, so that the arg-max of ``C − penalty`` is the
    maximum of ``β·C/255 + log prior``: in a corridor, where the scan cannot tell along-track
    shifts apart and unmapped space ahead pulls the match backwards, odometry decides. Yaw gets
    no prior: walls fix it well, and real odometry (Intel raw) has a yaw bias of ~1° a scan.
    """
    noise = cfg.motion
    d = np.asarray(increment, dtype=np.float64)
    dist = float(np.hypot(d[0], d[1]))
    s_xy = noise.sigma_xy_m + noise.alpha_xy * dist
    off = particles - means
    dxy = match.xy_offsets_cells() * cfg.grid.cell_m
    tx = off[:, 0, None, None] + dxy[None, None, :]  # (N, 1, S) over dx
    ty = off[:, 1, None, None] + dxy[None, :, None]  # (N, S, 1) over dy
    nll = 0.5 * (tx * tx + ty * ty) / s_xy**2  # (N, S, S)
    pen = nll * (255.0 / max(cfg.beta, 1e-9))
    return np.broadcast_to(pen[:, None, :, :], (off.shape[0], match.shifts_yaw, *pen.shape[1:]))


def _match(
    particles: np.ndarray,
    points: np.ndarray,
    grid: OccupancyGrid,
    cfg: SlamConfig,
    means: np.ndarray | None = None,
    increment: np.ndarray | None = None,
) -> tuple[np.ndarray, MatchResult]:
    """Coarse (optional, wider steps, smoother field, fewer beams) then fine correlation; each
    particle moves to its best shift (under the motion prior when ``means`` is given).
    Returns the moved particles and the fine result."""
    before = cfg.coarse if cfg.coarse_search else None
    dist, corner = window_distance(grid, particles, points, cfg.match, before)
    if cfg.coarse_search:
        lf = field_of(dist, corner, grid, cfg.coarse.sigma_m)
        sub = points[:: cfg.coarse.beam_stride]
        pen_c = None
        if means is not None and increment is not None and cfg.motion_prior:
            pen_c = (
                motion_penalty(particles, means, increment, cfg, cfg.coarse)
                / cfg.coarse.beam_stride
            )
        particles = apply_shift(particles, correlate(particles, sub, lf, cfg.coarse, pen_c).shift)
    lf = field_of(dist, corner, grid, cfg.match.sigma_m)
    pen = None
    if means is not None and increment is not None and cfg.motion_prior:
        pen = motion_penalty(particles, means, increment, cfg, cfg.match)
    res = correlate(particles, points, lf, cfg.match, pen)
    return apply_shift(particles, res.shift), res


def step(
    state: SlamState, scan: ScanInput, cfg: SlamConfig, rng: np.random.Generator
) -> tuple[SlamState, SlamStep]:
    """One filter step (see the module docstring); ``state`` is left unchanged."""
    n = cfg.n_particles
    dr = compose(state.dead_reckoning, np.asarray(scan.odom_increment, dtype=np.float64))
    points = match_points(scan, cfg)
    if state.n_steps == 0:
        particles = state.particles.copy()
        log_w = pf.log_normalize(state.log_w)
        score = 0.0
    elif cfg.proposal in ("optimal", "optimal_grid"):
        inc = np.asarray(scan.odom_increment, dtype=np.float64)
        means = compose(state.particles, inc)
        coarse = cfg.coarse if cfg.coarse_search else None
        gaussian = cfg.proposal == "optimal"
        prop = propose(
            means, points, state.grid, inc, cfg.motion, cfg.match, coarse, cfg.beta, rng, gaussian
        )
        assert prop.poses is not None
        particles = prop.poses
        log_w = pf.log_normalize(state.log_w + prop.log_evidence)
        score = float(np.max(prop.score))
    else:
        inc = np.asarray(scan.odom_increment, dtype=np.float64)
        means = compose(state.particles, inc)
        particles = predict(state.particles, inc, cfg.motion, rng)
        particles, res = _match(particles, points, state.grid, cfg, means, inc)
        log_w = pf.log_normalize(state.log_w + cfg.beta * res.score / 255.0)
        score = float(np.max(res.score))
    if cfg.estimate == "mode_mean" and state.n_steps > 0:
        best, best_pose = mode_estimate(
            particles, log_w, cfg.mode_sigma_xy_m, cfg.mode_sigma_yaw_rad
        )
    else:
        best = int(np.argmax(log_w))
        best_pose = particles[best].copy()
    base, closure, history, chain_z = state.grid, None, state.history, None
    if history is not None and state.n_steps > 0:
        chain_z = between(history.poses[-1], best_pose)  # the graph's edge from the step before
        history, closure, chain_z = try_close(
            history, best_pose, chain_z, scan, points, cfg.loops, cfg.grid
        )
        if closure is not None:
            particles = moved_rigidly(particles, best_pose, closure.poses[-1])
            best_pose = closure.poses[-1].copy()
            base = closure.grid
    grid, delta = integrate_scan(
        base,
        best_pose,
        scan.ranges_m,
        scan.angles_rad,
        scan.valid,
        scan.max_range_m,
        cfg.grid,
    )
    if closure is not None:
        delta = grid_change(state.grid, grid)
    if history is not None:
        history = history.appended(best_pose, scan, points, grid, chain_z, cfg.loops.snapshot_every)
    ess = pf.effective_sample_size(log_w)
    resampled = state.n_steps > 0 and ess < cfg.resample_ess_fraction * n
    kept_particles, kept_w = particles, log_w
    if resampled:
        idx = pf.systematic_resample(log_w, rng)
        kept_particles = particles[idx]
        kept_w = np.full(n, -np.log(n))
    truth = None if scan.truth_pose is None else np.asarray(scan.truth_pose, dtype=np.float64)
    record = SlamStep(
        index=scan.index,
        t_s=scan.t_s,
        particles=particles,
        log_w=log_w,
        best_index=best,
        best_pose=best_pose,
        dead_reckoning=dr,
        truth_pose=truth,
        ess=ess,
        resampled=bool(resampled),
        score=score,
        n_match_beams=int(points.shape[0]),
        grid_delta=delta,
        corrected_poses=None if closure is None else closure.poses,
        loop_step=-1 if closure is None else closure.old_step,
    )
    new_state = SlamState(kept_particles, kept_w, grid, dr, state.n_steps + 1, history)
    return new_state, record


def run(
    scans: Iterable[ScanInput],
    cfg: SlamConfig,
    rng: np.random.Generator,
    state: SlamState | None = None,
) -> Iterator[tuple[SlamState, SlamStep]]:
    """Run the filter over a log, yielding ``(state, step)`` after every scan."""
    st = initial_state(cfg) if state is None else state
    for scan in scans:
        st, rec = step(st, scan, cfg, rng)
        yield st, rec
