"""The run engine: a pure step function and a generator of immutable :class:`Step` records.

``localize_step(state, frame, ctx, rng) -> (state, Step)`` scores one query frame against the
map (every key frame, or once converged the ones under the particles plus a random sample),
runs the route filter's prediction and update, and packs what happened into a ``Step``.
:func:`localize` drives it over a frame source. The CLI, the tests and the web app all run
visual localization through these two functions.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Generator, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.allocator import keep_freed_memory
from vizloc.blas import one_blas_thread
from vizloc.errors import ConfigError, InputError
from vizloc.io.prefetch import prefetch
from vizloc.io.sources import Frame, FrameSource, open_source
from vizloc.route import filter as rf
from vizloc.route import stops
from vizloc.route.describe import describe_at, described_frames, describes_at_scale, scoring_query
from vizloc.route.keyframes import KeyframeMap
from vizloc.route.scorers import Scorer
from vizloc.route.scoring import SCORER_NAMES, make_scorer
from vizloc.route.truth import IndexTruth as IndexTruth  # the engine's entry points, too
from vizloc.route.truth import TrackTruth as TrackTruth
from vizloc.route.truth import Truth
from vizloc.route.truth import make_truth as make_truth
from vizloc.run.checkpoint import Checkpoint


def _frozen(a: np.ndarray, dtype: Any) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Step:
    """One filter step. Immutable: arrays are read-only copies; later steps never change it.

    particles: ``(N, 2)`` float32, columns ``s_m`` (arc length) and ``v_mps``.
    log_weights: ``(N,)`` float32 normalised log weights (after the update, before resampling).
    scored_idx / scores: ``(S,)`` key frames scored this step and their K(t).
    top_idx / top_scores: ``(k,)`` best-matching key frames, best first.
    error: absolute error in the run's ``error_unit`` (frames or metres), None without truth.
    localization: ``searching`` (no fix yet), ``localized`` or ``lost`` (a fix was lost); see
        :mod:`vizloc.route.filter`. ``converged`` is true exactly when it is ``localized``.
    outside_map: the vehicle is beyond one of the map's ends: the estimate lies there, or the
        estimate left the map through it and the filter has not been localized since (the
        step's estimate is then that end, or beyond it).
    standing: the frame showed the vehicle standing still, and the step held the filter
        (:mod:`vizloc.route.stops`).
    """

    step: int
    frame_index: int
    t_s: float
    particles: np.ndarray
    log_weights: np.ndarray
    estimate_s_m: float
    estimate_xy_m: np.ndarray
    estimate_yaw_rad: float
    estimate_frame: float
    spread_m: float
    ess: float
    resampled: bool
    injected: int
    converged: bool
    scored_idx: np.ndarray
    scores: np.ndarray
    top_idx: np.ndarray
    top_scores: np.ndarray
    truth_s_m: float | None = None
    truth_frame: float | None = None
    error: float | None = None
    localization: str = "searching"
    outside_map: bool = False
    standing: bool = False

    def to_record(self) -> dict[str, Any]:
        """A dict for :meth:`vizloc.run.store.RunStore.append`."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    @classmethod
    def from_record(cls, rec: dict[str, Any]) -> Step:
        """Inverse of :meth:`to_record` (arrays stay read-only)."""
        return cls(**{name: rec[name] for name in cls.__dataclass_fields__ if name in rec})


@dataclass(frozen=True)
class OdometrySpeed:
    """Speed measurements of the query drive, ``t_s (K,)`` and ``speed_mps (K,)``."""

    t_s: np.ndarray
    speed_mps: np.ndarray

    def at(self, t_s: float) -> float:
        return float(np.interp(t_s, self.t_s, self.speed_mps))


@dataclass(frozen=True)
class LocalizeConfig:
    """Parameters of a visual localization run."""

    scorer: str = "combined"
    filter: rf.RouteFilterConfig = field(default_factory=rf.RouteFilterConfig)
    fps: float | None = None
    start: int = 0
    stop: int | None = None
    stride: int = 1
    # Where query frames are decoded and described: "process" (a child process, so the
    # filter keeps a core of its own), "thread" (a read-ahead thread), or "auto": a process
    # for queries of at least PROCESS_MIN_PIXELS (frames × pixels per frame) on a machine
    # with two or more cores.
    frame_worker: str = "auto"
    # The query camera's scale relative to the map's camera, when it is known: each query
    # frame is scaled about its centre by it before it is described (0.92 undoes a crop of
    # 8 % of each dimension; 1: the frames as they are). Only the combined scorer takes it.
    query_scale: float = 1.0
    # A query frame of another aspect ratio than the map's frames: "fit" takes the query
    # camera to share the map camera's horizontal field of view, and crops or mirrors rows
    # about the centre to the map's aspect before it is described (a 16:9 video against a
    # 4:3 map: its frames are the map's central 75 % of rows); "stretch" resizes it as it is.
    query_aspect: str = "fit"

    def validate(self) -> None:
        if self.scorer not in SCORER_NAMES:
            raise ConfigError("scorer", f"unknown scorer {self.scorer!r}; known: {SCORER_NAMES}")
        if self.stride < 1:
            raise ConfigError("stride", "must be >= 1")
        if self.start < 0:
            raise ConfigError("start", "must be >= 0")
        if self.frame_worker not in FRAME_WORKERS:
            raise ConfigError(
                "frame_worker",
                f"must be one of {', '.join(FRAME_WORKERS)}, got {self.frame_worker!r}",
            )
        if self.query_aspect not in QUERY_ASPECTS:
            raise ConfigError(
                "query_aspect",
                f"must be one of {', '.join(QUERY_ASPECTS)}, got {self.query_aspect!r}",
            )
        if not 0.5 <= self.query_scale <= 2.0:
            raise ConfigError("query_scale", f"must be in [0.5, 2], got {self.query_scale}")
        if self.query_scale != 1.0 and not describes_at_scale(make_scorer(self.scorer)):
            raise ConfigError(
                "query_scale", f"the {self.scorer} scorer describes frames at scale 1 only"
            )
        self.filter.validate()


FRAME_WORKERS = ("auto", "process", "thread")
QUERY_ASPECTS = ("fit", "stretch")
# A describing child process costs ~0.25 s of CPU to start, and pickling every descriptor
# across a pipe; it pays off when decoding + describing is real work beside the filter. That
# work is about 0.27 ms + 7 ns per pixel per frame (2.4 ms for a 640×480 H.264 frame, 0.4 ms
# for 160×120): the threshold is 600 frames of 640×480 (1.4 s of work). Smaller queries are
# described on a read-ahead thread (a 741-frame 160×120 query — bench/load.py's — ran faster
# alone that way, and under load the child's start-up and pipe were pure overhead).
PROCESS_MIN_PIXELS = 600 * 640 * 480


@dataclass(frozen=True)
class LocalizeContext:
    """Everything a step needs that does not change during a run."""

    kmap: KeyframeMap
    model: rf.RouteModel
    scorer: Scorer
    descriptors: np.ndarray  # (M, h, w)
    cfg: LocalizeConfig
    truth: Truth | None = None
    odometry: OdometrySpeed | None = None
    # the map frames' width / height a query frame is fitted to (None: described as it is)
    aspect: float | None = None

    def describe(self, image: np.ndarray) -> np.ndarray:
        """A query frame's descriptor, as the run's configuration says (its scale, aspect)."""
        return describe_at(self.scorer, image, self.cfg.query_scale, self.aspect)


def make_context(
    kmap: KeyframeMap,
    cfg: LocalizeConfig,
    truth: Truth | None = None,
    odometry: OdometrySpeed | None = None,
) -> LocalizeContext:
    """Bind a map, a scorer and the run's configuration."""
    cfg.validate()
    texture_rel = None
    if kmap.texture is not None and kmap.texture.shape == (kmap.size,):
        median = float(np.median(kmap.texture))
        if median > 0:
            texture_rel = np.asarray(kmap.texture, dtype=np.float64) / median
    descriptors = np.ascontiguousarray(kmap.descriptors(cfg.scorer))
    scorer = make_scorer(cfg.scorer)
    want = scorer.describe(np.zeros((64, 64, 3), dtype=np.uint8)).shape
    if descriptors.shape[1:] != want:
        raise InputError(
            kmap.path,
            f"the map's {cfg.scorer} descriptors are {descriptors.shape[1:]}, this vizloc makes {want}: "
            "rebuild the map with this version",
        )
    model = rf.RouteModel(
        keyframe_s_m=np.asarray(kmap.s_m, dtype=np.float64),
        nominal_speed_mps=kmap.nominal_speed_mps,
        keyframe_spacing_m=kmap.keyframe_spacing_m,
        keyframe_texture_rel=texture_rel,
        keyframe_change=stops.keyframe_changes(descriptors) if stops.tells_stops(scorer) else None,
    )
    aspect = kmap.frame_aspect if cfg.query_aspect == "fit" else None
    return LocalizeContext(kmap, model, scorer, descriptors, cfg, truth, odometry, aspect)


def score_frame(
    ctx: LocalizeContext,
    image: np.ndarray,
    state: rf.FilterState,
    rng: np.random.Generator,
    query: Any = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, rf.FilterState, np.ndarray | None]:
    """K(t) of a frame: ``(scored_idx (S,), scores (S,), z_full (M,), state, sampled)``.

    ``z_full`` holds the standard scores of the key-frame-normalised K (0 where not scored);
    the returned state carries the updated per-key-frame means; ``sampled`` are the key frames
    scored as a random sample of the map (None: every key frame was scored). ``query`` is the
    frame's descriptor when it was already computed (``ctx.scorer.describe``, or its
    :func:`~vizloc.route.describe.scoring_query`).
    """
    if query is None:
        query = ctx.describe(image)
    m = ctx.descriptors.shape[0]
    subset, random_part = rf.keyframes_to_score(state, ctx.model, ctx.cfg.filter, rng)
    if subset is None:
        idx = np.arange(m)
        scores = ctx.scorer.score(query, ctx.descriptors)
    else:
        idx = subset
        scores = ctx.scorer.score(query, ctx.descriptors, index=subset)
    sample = None  # positions in idx of the map's random sample (None: all were scored)
    if subset is not None:
        assert random_part is not None
        sample = np.searchsorted(subset, random_part)
    adjusted, kf_mean, kf_count = rf.keyframe_normalise(
        scores, idx, state, ctx.cfg.filter, background=sample
    )
    z = rf.standard_scores(adjusted, adjusted if sample is None else adjusted[sample])
    z_full = np.zeros(m)
    z_full[idx] = z
    if kf_mean.size:
        state = replace(state, kf_mean=kf_mean, kf_count=kf_count)
    return idx, np.asarray(scores, dtype=np.float32), z_full, state, random_part


def localize_step(
    state: rf.FilterState,
    frame: Frame,
    step_index: int,
    ctx: LocalizeContext,
    rng: np.random.Generator,
    query: Any = None,
) -> tuple[rf.FilterState, Step]:
    """One filter step on one query frame: predict, score, update. Pure but for ``rng``.

    ``query``: the frame's descriptor (or its scoring query), if computed ahead (the result
    is the same).
    """
    fcfg = ctx.cfg.filter
    dt = 0.0 if state.t_s is None else frame.t_s - state.t_s
    if query is None:
        query = ctx.describe(frame.gray_image())
    # the descriptor a stop is told by (None: this scorer's does not tell one)
    now = stops.unit(stops.descriptor_of(query)) if stops.tells_stops(ctx.scorer) else None
    standing = now is not None and stops.standing(state, now, ctx.model, fcfg)
    if standing:
        idx, scores, z_full, _, _ = score_frame(ctx, frame.image, state, rng, query)
        particles = state.particles
        new_state, upd = stops.hold(state, dt, z_full, ctx.model, fcfg)
    else:
        change = stops.change_since_moved(state, now)  # the frame's novelty, and its history
        odo = None if ctx.odometry is None else ctx.odometry.at(frame.t_s)
        # where the stop logic holds a standing camera's steps, this one shows it moving
        moving = now is not None and fcfg.stop_max_change > 0 and odo is None
        particles = (
            rf.predict(state, dt, ctx.model, fcfg, rng, odo, moving=moving)
            if state.t_s is not None
            else state.particles
        )
        idx, scores, z_full, scored, sampled = score_frame(
            ctx, frame.image, replace(state, particles=particles), rng, query
        )
        # `scored` carries the updated key-frame means; the update starts from the old particles.
        new_state, upd = rf.update(
            replace(scored, particles=state.particles),
            particles,
            z_full,
            frame.t_s,
            ctx.model,
            fcfg,
            rng,
            sampled=sampled,
            moving=moving,
            novelty=stops.novelty(state, change, fcfg),
        )
        new_state = stops.moved_on(new_state, now, change, fcfg)  # a stop is measured from here
    k = min(fcfg.top_k, idx.size)
    top = np.argpartition(-scores, k - 1)[:k] if k < scores.size else np.arange(scores.size)
    order = top[np.argsort(-scores[top], kind="stable")]
    est_s = upd.estimate_s_m
    est_xy = ctx.kmap.point_at(np.array([est_s]))[0]
    est_frame = float(ctx.kmap.frame_at(np.array([est_s]))[0])
    truth_s = truth_frame = error = None
    if ctx.truth is not None:
        truth = ctx.truth.at(frame.index, frame.t_s)
        if np.isfinite(truth[1]):  # a correspondence table may leave frames out
            truth_s, truth_frame = truth
            error = float(ctx.truth.error(est_s, est_frame, truth, frame.index))
    step = Step(
        step=step_index,
        frame_index=frame.index,
        t_s=float(frame.t_s),
        particles=_frozen(particles, np.float32),
        log_weights=_frozen(upd.log_w, np.float32),
        estimate_s_m=float(est_s),
        estimate_xy_m=_frozen(est_xy, np.float64),
        estimate_yaw_rad=float(ctx.kmap.heading_at(np.array([est_s]))[0]),
        estimate_frame=est_frame,
        spread_m=float(upd.spread_m),
        ess=float(upd.ess),
        resampled=upd.resampled,
        injected=upd.injected,
        converged=upd.converged,
        scored_idx=_frozen(idx, np.int32),
        scores=_frozen(scores, np.float32),
        top_idx=_frozen(idx[order], np.int32),
        top_scores=_frozen(scores[order], np.float32),
        truth_s_m=truth_s,
        truth_frame=truth_frame,
        error=error,
        localization=upd.localization,
        outside_map=upd.outside_map,
        standing=standing,
    )
    return new_state, step


def initial_checkpoint(ctx: LocalizeContext, seed: int) -> Checkpoint:
    """Step 0 of a run: the seeded generator after the global initialisation of the filter."""
    rng = np.random.default_rng(seed)
    state = rf.init_state(ctx.model, ctx.cfg.filter, rng)
    return Checkpoint(0, ctx.cfg.start, state, dict(rng.bit_generator.state))


def run_fingerprint(ctx: LocalizeContext, seed: int) -> str:
    """A short hash of what decides a run's steps: configuration, seed, map, truth.

    A checkpoint carries it, so a run is never resumed with another configuration.
    """
    truth = None
    if ctx.truth is not None:
        truth = [type(ctx.truth).__name__, ctx.truth.unit, ctx.truth.tolerance]
    odo = None
    if ctx.odometry is not None:
        odo = hashlib.sha256(ctx.odometry.t_s.tobytes() + ctx.odometry.speed_mps.tobytes())
    doc = {
        "cfg": asdict(ctx.cfg),
        "seed": int(seed),
        "map": hashlib.sha256(np.ascontiguousarray(ctx.model.keyframe_s_m).tobytes()).hexdigest(),
        "descriptors": list(ctx.descriptors.shape),
        "truth": truth,
        "odometry": None if odo is None else odo.hexdigest(),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def localize_steps(
    ctx: LocalizeContext, src: FrameSource, start: Checkpoint
) -> Generator[tuple[Step, Checkpoint], None, None]:
    """Steps ``start.steps, …`` of a run, each with the checkpoint right after it.

    The query source is read from ``start.next_frame`` on (same stride and stop as the run's
    configuration); frames are decoded and described ahead (:func:`described_query`), which
    stops when the generator is closed.
    """
    cfg = ctx.cfg
    keep_freed_memory()  # this process computes the steps
    rng = start.make_rng()
    state = start.state
    described = described_query(ctx, src, start.next_frame)
    try:
        for k, (frame, query_desc) in enumerate(described, start=start.steps):
            with one_blas_thread():  # the step's products are small: see vizloc.blas
                state, step = localize_step(state, frame, k, ctx, rng, query_desc)
            after = Checkpoint(
                k + 1, frame.index + cfg.stride, state, dict(rng.bit_generator.state)
            )
            yield step, after
    finally:
        described.close()


def described_query(
    ctx: LocalizeContext, src: FrameSource, first: int
) -> Generator[tuple[Frame, Any], None, None]:
    """``(frame, query)`` of the query frames from ``first`` on, decoded ahead of the filter;
    ``query`` is the frame's :func:`~vizloc.route.describe.scoring_query`, described as
    :meth:`LocalizeContext.describe` says.

    On a thread (:func:`vizloc.io.prefetch.prefetch`), or in a child process
    (:func:`vizloc.route.describe.described_frames`, frames without pixels) as the
    configuration's ``frame_worker`` says.
    """
    c = ctx.cfg
    end = src.meta.frames if c.stop is None else min(c.stop, src.meta.frames)
    n = len(range(first, end, c.stride))
    pixels = n * src.meta.width * src.meta.height
    use_process = c.frame_worker == "process" or (
        c.frame_worker == "auto" and pixels >= PROCESS_MIN_PIXELS and (os.cpu_count() or 1) > 1
    )
    if use_process:
        return described_frames(
            src.meta.path,
            ctx.scorer,
            fps=c.fps,
            start=first,
            stop=c.stop,
            stride=c.stride,
            prepare=True,
            scale=c.query_scale,
            aspect=ctx.aspect,
        )
    frames = src.frames(start=first, stop=c.stop, stride=c.stride, color=False)
    return prefetch((f, scoring_query(ctx.scorer, ctx.describe(f.gray_image()))) for f in frames)


def localize(
    ctx: LocalizeContext,
    query: str | Path,
    seed: int = 0,
    resume: Checkpoint | None = None,
) -> Iterator[Step]:
    """Run the route filter over a query video or image folder, yielding one Step per frame.

    ``resume``: go on from a checkpoint of a run with the same ``ctx`` and ``seed`` (the
    steps from ``resume.steps`` on are those of the uninterrupted run).
    """
    start = initial_checkpoint(ctx, seed) if resume is None else resume
    with open_source(query, fps=ctx.cfg.fps) as src:
        steps = localize_steps(ctx, src, start)
        try:
            for step, _ in steps:
                yield step
        finally:
            steps.close()
