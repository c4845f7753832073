"""The visual run kind: a query localized against a map, as the run driver computes it.

:class:`VisualRun` is what :mod:`vizloc.run.driver` needs of a visual run (metadata,
fingerprint, initial checkpoint, the steps from a checkpoint — on the caller's thread or in a
child process —, the exports); :func:`from_meta` rebuilds it from a store's metadata for
resume; :func:`run_localization` is ``vizloc localize``.

A run folder holds::

    store/            the RunStore (every Step; see vizloc.run.store)
    trajectory.csv    t_s,x_m,y_m,yaw_rad plus step, frame_index, estimate_s_m, spread_m, ess,
                      converged, truth_s_m, error, localization (searching / localized /
                      lost), outside_map, standing
    trajectory.tum    the estimate in TUM format (evo_ape reads it)
    metrics.json      frames, converged_at_frame, fraction_within_tolerance (overall and after
                      convergence), tolerance, median_error, error_unit, timings
    report.html       the thesis's figures for the run

The CLI writes the folder under a temporary sibling name and renames it when complete.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.configs import apply_mapping, flat_keys, renamed_fields
from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.io.sources import open_source
from vizloc.route.engine import (
    LocalizeConfig,
    LocalizeContext,
    Step,
    initial_checkpoint,
    make_context,
    run_fingerprint,
)
from vizloc.route.events import visual_signals
from vizloc.route.filter import FilterState, RouteFilterConfig
from vizloc.route.keyframes import load_map
from vizloc.route.report import write_report
from vizloc.route.speed import load_speed_csv
from vizloc.route.truth import make_truth
from vizloc.route.truthfiles import query_frame_count
from vizloc.route.worker import Records, records_here, records_in_child
from vizloc.run import metrics as mx
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.compare import Track
from vizloc.run.driver import CheckpointPolicy
from vizloc.run.events import Signals
from vizloc.run.folder import run_in_folder
from vizloc.run.store import RunStore, write_json_atomic

NAME = "visual"
STATE_TYPES = {"FilterState": FilterState}


def n_particles_of(meta: Mapping[str, Any]) -> int:
    """The particle count of the run of a store's metadata (``particles`` in stores before)."""
    return int(meta.get("n_particles", meta.get("particles", 0)))


def run_meta(
    ctx: LocalizeContext, query: str | Path, seed: int, map_dir: str | Path
) -> dict[str, Any]:
    """The metadata a visual run's store carries (see vizloc.run.metrics / vizloc.route.report)."""
    kmap = ctx.kmap
    return {
        "kind": "visual",
        "map": str(map_dir),
        "query": str(query),
        "scorer": ctx.cfg.scorer,
        "n_particles": ctx.cfg.filter.n_particles,
        "seed": seed,
        "error_unit": None if ctx.truth is None else ctx.truth.unit,
        "tolerance": None if ctx.truth is None else ctx.truth.tolerance,
        "n_keyframes": kmap.size,
        "keyframe_s_m": [float(s) for s in kmap.s_m],
        "route_length_m": kmap.length_m,
        "config": asdict(ctx.cfg),
        "status": "running",
    }


def write_exports(
    run_dir: Path,
    store: RunStore,
    extra_metrics: dict[str, Any] | None = None,
    report: bool = True,
) -> dict[str, Any]:
    """trajectory.csv, trajectory.tum, metrics.json and report.html from a finished store.

    The store is read once (:func:`vizloc.run.metrics.read_series`); the report reuses the series.
    ``report=False`` leaves the report out (its figures are most of the cost, ~0.8 s of
    matplotlib; the dashboard renders it when it is first asked for).
    """
    if len(store) == 0:
        raise VizlocError(f"{store.path}: the run has no steps")
    series = mx.read_series(store, score_rows=800)
    c = series.scalars
    extra: dict[str, np.ndarray] = {
        name: c[name].astype(np.float64)
        for name in (
            "step",
            "frame_index",
            "estimate_s_m",
            "spread_m",
            "ess",
            "converged",
            "truth_s_m",
            "error",
        )
    }
    extra["localization"] = c["localization"]
    extra["outside_map"] = c["outside_map"].astype(np.float64)
    extra["standing"] = c["standing"].astype(np.float64)
    mx.write_trajectory_csv(
        run_dir / "trajectory.csv", c["t_s"], series.estimate_xy_m, c["estimate_yaw_rad"], extra
    )
    mx.write_tum(run_dir / "trajectory.tum", c["t_s"], series.estimate_xy_m, c["estimate_yaw_rad"])
    metrics = mx.metrics_from_series(series, store.meta)
    metrics.update(extra_metrics or {})
    write_json_atomic(run_dir / "metrics.json", metrics)
    if report:
        write_report(run_dir, store, metrics, series=series)
    return metrics


def run_inputs(
    map_dir: str | Path,
    query: str | Path,
    truth: str | Path | None,
    tolerance: float | None,
    odometry: str | Path | None,
) -> dict[str, Any]:
    """What a run was started with, as absolute paths: the ``inputs`` of its metadata, from
    which :func:`resume_localization` rebuilds its context."""

    def absolute(p: str | Path | None) -> str | None:
        return None if p is None else str(Path(p).resolve())

    return {
        "map": absolute(map_dir),
        "query": absolute(query),
        "truth": "index" if str(truth) == "index" else absolute(truth),
        "tolerance": tolerance,
        "odometry": absolute(odometry),
    }


# RouteFilterConfig fields added since runs were first stored; 0 turns each off
_FILTER_ADDED_OFF = ("novelty_change", "novelty_typical_rel", "relocalize_now_min_z")


def config_from_meta(cfg: Mapping[str, Any]) -> LocalizeConfig:
    """The :class:`LocalizeConfig` of a store's ``config`` (``asdict`` of it) back."""
    fields = dict(cfg)
    # a run stored before query_aspect described every query frame as it was (stretched)
    fields.setdefault("query_aspect", "stretch")
    try:
        stored = dict(renamed_fields(RouteFilterConfig, fields["filter"]))
        for name in _FILTER_ADDED_OFF:  # a run stored before these existed ran without them
            stored.setdefault(name, 0.0)
        fields["filter"] = RouteFilterConfig(**stored)
        return LocalizeConfig(**fields)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"the run's config does not fit this vizloc ({exc})") from None


class VisualRun:
    """A visual localization run (a :class:`vizloc.run.kinds.RunKind`).

    ``worker``: where the steps are computed, ``"thread"`` (the caller's) or ``"process"``
    (a child, :func:`records_in_child`; the dashboard's runs). ``report``: write the HTML
    report with the exports (the dashboard renders it when first asked for).
    """

    name = NAME
    state_types = STATE_TYPES
    compress: tuple[str, ...] = ()

    def __init__(
        self,
        map_dir: str | Path,
        query: str | Path,
        cfg: LocalizeConfig | None = None,
        truth: str | Path | None = None,
        tolerance: float | None = None,
        odometry: str | Path | None = None,
        seed: int = 0,
        worker: str = "thread",
        report: bool = True,
    ) -> None:
        if int(seed) != seed or not 0 <= seed < 2**63:
            raise ConfigError("seed", f"must be an integer in [0, 2^63), got {seed!r}")
        if worker not in ("thread", "process"):
            raise ConfigError("worker", f"must be thread or process, got {worker!r}")
        self.cfg = cfg or LocalizeConfig()
        self.map_dir, self.query = map_dir, query
        self.inputs = run_inputs(map_dir, query, truth, tolerance, odometry)
        self.seed = int(seed)
        self.worker = worker
        self.report = report
        kmap = load_map(map_dir)
        self.ctx = make_context(
            kmap,
            self.cfg,
            make_truth(kmap, truth, tolerance, query_frame_count(query, self.cfg.fps)),
            None if odometry is None else load_speed_csv(odometry),
        )

    @classmethod
    def from_context(
        cls, ctx: LocalizeContext, query: str | Path, seed: int = 0, map_dir: str | Path = ""
    ) -> VisualRun:
        """The run of an existing context (the map, truth and odometry already loaded)."""
        run = cls.__new__(cls)
        run.cfg, run.ctx, run.seed = ctx.cfg, ctx, int(seed)
        run.map_dir, run.query = map_dir or ctx.kmap.path, query
        run.inputs = run_inputs(run.map_dir, query, None, None, None)
        run.worker, run.report = "thread", True
        return run

    def meta(self) -> dict[str, Any]:
        meta = run_meta(self.ctx, self.query, self.seed, self.map_dir)
        meta["inputs"] = dict(self.inputs)
        return meta

    def fingerprint(self) -> str:
        return run_fingerprint(self.ctx, self.seed)

    def initial(self) -> Checkpoint:
        return initial_checkpoint(self.ctx, self.seed)

    def total(self) -> int:
        c = self.cfg
        with open_source(self.inputs["query"], fps=c.fps) as src:
            frames = src.meta.frames
        stop = frames if c.stop is None else min(c.stop, frames)
        return len(range(c.start, stop, c.stride))

    def steps(self, start: Checkpoint) -> Records:
        if self.worker == "process":
            return records_in_child(self.inputs, self.cfg, self.seed, start)
        return records_here(self.ctx, self.inputs["query"], start)

    def exports(
        self, folder: Path, store: RunStore, last: Checkpoint, timing: Mapping[str, float]
    ) -> dict[str, Any]:
        extra = {"seconds": timing["seconds"], "frames_per_s": timing["steps_per_s"]}
        return write_exports(folder, store, extra, report=self.report)


def from_meta(meta: Mapping[str, Any], worker: str = "thread") -> VisualRun:
    """The run of a store's metadata (``inputs``, ``config``, ``seed``) again."""
    inputs = meta["inputs"]
    return VisualRun(
        inputs["map"],
        inputs["query"],
        config_from_meta(meta["config"]),
        inputs["truth"],
        inputs["tolerance"],
        inputs["odometry"],
        int(meta["seed"]),
        worker=worker,
    )


def track_of(store: RunStore) -> Track:
    """What a visual run is compared on (:mod:`vizloc.run.compare`): the query frame of each
    step, the estimate in frames (frame-index truth) or metres along the route, the error."""
    series = mx.read_series(store)
    c = series.scalars
    unit = store.meta.get("error_unit")
    pos = c["estimate_frame"] if unit == "frames" else c["estimate_s_m"]
    kmap = load_map(store.meta["inputs"]["map"])
    truth_s = np.asarray(c["truth_s_m"], dtype=np.float64)
    truth_xy = np.full((len(truth_s), 2), np.nan)
    known = np.isfinite(truth_s)
    if known.any():
        truth_xy[known] = kmap.point_at(truth_s[known])
    route = kmap.frames_xy_m[np.unique(np.linspace(0, len(kmap.frames_xy_m) - 1, 800).astype(int))]
    return Track(
        align=c["frame_index"].astype(np.int64),
        position=np.asarray(pos, dtype=np.float64)[:, None],
        error=np.asarray(c["error"], dtype=np.float64),
        localized=c["converged"].astype(bool),
        ess=np.asarray(c["ess"], dtype=np.float64) / max(1, n_particles_of(store.meta)),
        tolerance=store.meta.get("tolerance"),
        unit=unit,
        xy_m=np.asarray(series.estimate_xy_m, dtype=np.float64),
        truth_xy_m=truth_xy,
        route_xy_m=np.asarray(route, dtype=np.float64),
    )


def event_signals(store: RunStore) -> Signals:
    """What the run's bookmarks are found in (:mod:`vizloc.run.events`)."""
    return visual_signals(mx.read_series(store), store.meta)


FORK_FIXED = ("scorer", "filter.n_particles", "fps", "start", "stop", "stride")


def config_of(meta: Mapping[str, Any]) -> LocalizeConfig:
    """The configuration of the run of a store's metadata."""
    return config_from_meta(meta["config"])


def fork_config(meta: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """The configuration (as stored) of a fork of the run of ``meta`` with ``params`` over it.

    The map, the query and the truth stay the parent's; :data:`FORK_FIXED` cannot change
    either (the particle count, the frames read, the scorer whose calibration the state
    holds): a key among them is a ConfigError naming it, as is an unknown key or a bad value.
    """
    parent = config_of(meta)
    for key in flat_keys(params, parent):
        if key in FORK_FIXED:
            raise ConfigError(key, "cannot change in a fork (it is the parent's to step k)")
    cfg = apply_mapping(parent, params)
    cfg.validate()
    return asdict(cfg)


def forked(meta: Mapping[str, Any], params: Mapping[str, Any], worker: str = "thread") -> VisualRun:
    """The run of a fork of the run of ``meta`` with ``params`` (:func:`fork_config`)."""
    return from_meta({**meta, "config": fork_config(meta, params)}, worker=worker)


def run_localization(
    map_dir: str | Path,
    query: str | Path,
    out_dir: str | Path,
    cfg: LocalizeConfig | None = None,
    truth: str | Path | None = None,
    tolerance: float | None = None,
    odometry: str | Path | None = None,
    seed: int = 0,
    progress: Callable[[Step], None] | None = None,
    checkpoints: CheckpointPolicy | None = None,
) -> dict[str, Any]:
    """Localize ``query`` against the map, writing the run folder ``out_dir`` atomically.

    The run is computed in ``.NAME.partial`` beside ``out_dir`` (:mod:`vizloc.run.folder`), with
    checkpoints as ``checkpoints`` says, and renamed when complete. A run that is killed
    leaves that folder behind, and ``vizloc resume`` goes on with it; a Ctrl-C checkpoints
    where it stopped and raises :class:`~vizloc.run.driver.RunInterrupted`; any other error
    removes it. Returns the run's metrics (also in ``out_dir/metrics.json``).
    """
    run = VisualRun(map_dir, query, cfg, truth, tolerance, odometry, seed)
    on_step = None if progress is None else (lambda rec: progress(Step.from_record(rec)))
    return run_in_folder(run, out_dir, checkpoints, on_step)


def step_numbers(store: RunStore) -> dict[str, Any]:
    """Every step's numbers as the run player shows them (:func:`vizloc.route.clip.step_numbers`)."""
    from vizloc.route.clip import step_numbers as numbers

    return numbers(store)


def clip_painter(store: RunStore, layout: str, steps: tuple[int, int]) -> Any:
    """The video-clip painter of a visual run (:class:`vizloc.route.clip.VisualPainter`)."""
    from vizloc.route.clip import VisualPainter  # OpenCV drawing, loaded for clips only

    return VisualPainter(store, layout, steps)


def read_metrics(run_dir: str | Path) -> dict[str, Any]:
    """metrics.json of a finished run."""
    p = Path(run_dir) / "metrics.json"
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(p, f"cannot read run metrics: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(p, "run metrics are not a JSON object")
    return data
