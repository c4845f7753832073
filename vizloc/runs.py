"""A visual localization run from start to finish: steps into a RunStore, then the exports.

A run folder holds::

    store/            the RunStore (every Step; see vizloc.store)
    trajectory.csv    t_s,x_m,y_m,yaw_rad plus step, frame_index, estimate_s_m, spread_m, ess,
                      converged, truth_s_m, error, localization (searching / localized /
                      lost), outside_map
    trajectory.tum    the estimate in TUM format (evo_ape reads it)
    metrics.json      frames, converged_at_frame, fraction_within_tolerance (overall and after
                      convergence), tolerance, median_error, error_unit, timings
    report.html       the thesis's figures for the run

The CLI writes the folder under a temporary sibling name and renames it when complete.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from vizloc import metrics as mx
from vizloc.checkpoint import Checkpoint, CheckpointMismatch, load_checkpoint
from vizloc.engine import (
    LocalizeConfig,
    LocalizeContext,
    OdometrySpeed,
    Step,
    initial_checkpoint,
    make_context,
    make_truth,
    run_fingerprint,
)
from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.keyframes import load_map
from vizloc.report import write_report
from vizloc.run_loop import (
    CheckpointPolicy,
    FolderLock,
    RunInterrupted,
    compute_steps,
    partial_dir,
)
from vizloc.store import RunStore, StoreCorrupt, write_json_atomic
from vizloc.truthfiles import query_frame_count

STORE_DIR = "store"


def load_speed_csv(path: str | Path) -> OdometrySpeed:
    """Read a speed/odometry CSV with header ``t_s,speed_mps`` (increasing times)."""
    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(p, "empty file")
        cols = [h.strip() for h in header]
        if "t_s" not in cols or "speed_mps" not in cols:
            raise InputError(p, f"header must have t_s and speed_mps, got {cols}", 1)
        it, iv = cols.index("t_s"), cols.index("speed_mps")
        t: list[float] = []
        v: list[float] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                tt, vv = float(row[it]), float(row[iv])
            except (ValueError, IndexError):
                raise InputError(
                    p, f"bad row {row!r}: need numbers for t_s and speed_mps", line_no
                ) from None
            if not (np.isfinite(tt) and np.isfinite(vv)) or vv < 0:
                raise InputError(
                    p, f"t_s must be finite and speed_mps finite and >= 0, got {row!r}", line_no
                )
            if t and tt <= t[-1]:
                raise InputError(p, f"t_s {tt} does not increase (previous {t[-1]})", line_no)
            t.append(tt)
            v.append(vv)
    if len(t) < 2:
        raise InputError(p, "need at least 2 speed rows")
    return OdometrySpeed(np.asarray(t), np.asarray(v))


def run_meta(
    ctx: LocalizeContext, query: str | Path, seed: int, map_dir: str | Path
) -> dict[str, Any]:
    """The metadata a visual run's store carries (see vizloc.metrics / vizloc.report)."""
    kmap = ctx.kmap
    return {
        "kind": "visual",
        "map": str(map_dir),
        "query": str(query),
        "scorer": ctx.cfg.scorer,
        "particles": ctx.cfg.filter.particles,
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

    The store is read once (:func:`vizloc.metrics.read_series`); the report reuses the series.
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

    The run is computed in ``.NAME.partial`` beside ``out_dir`` (:mod:`vizloc.run_loop`), with
    checkpoints as ``checkpoints`` says, and renamed when complete. A run that is killed
    leaves that folder behind, and :func:`resume_localization` goes on with it; a Ctrl-C
    checkpoints where it stopped and raises :class:`~vizloc.run_loop.RunInterrupted`; any
    other error removes it. Returns the run's metrics (also in ``out_dir/metrics.json``).
    """
    out = Path(out_dir)
    partial = partial_dir(out)
    if out.exists():
        raise VizlocError(f"{out}: run folder already exists")
    if partial.exists():
        raise VizlocError(
            f"{out}: an interrupted run of it is in {partial}: `vizloc resume {out}` goes on "
            "with it (or remove that folder to start again)"
        )
    if seed < 0:
        raise ConfigError("seed", "must be >= 0")
    cfg = cfg or LocalizeConfig()
    policy = checkpoints or CheckpointPolicy()
    policy.validate()
    kmap = load_map(map_dir)
    ctx = make_context(
        kmap,
        cfg,
        make_truth(kmap, truth, tolerance, query_frame_count(query, cfg.fps)),
        None if odometry is None else load_speed_csv(odometry),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    partial.mkdir()
    lock = FolderLock(partial)
    try:
        meta = run_meta(ctx, query, seed, map_dir)
        meta["inputs"] = run_inputs(map_dir, query, truth, tolerance, odometry)
        store = RunStore.create(partial / STORE_DIR, meta)
        with store:
            start = initial_checkpoint(ctx, seed)
            key = run_fingerprint(ctx, seed)
            metrics = finish_run(ctx, query, store, start, key, partial, out, policy, progress)
    except RunInterrupted:
        raise  # the partial folder stays, checkpointed where it stopped
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        lock.release()
    return metrics


def finish_run(
    ctx: LocalizeContext,
    query: str | Path,
    store: RunStore,
    start: Checkpoint,
    key: str,
    partial: Path,
    out: Path,
    policy: CheckpointPolicy,
    progress: Callable[[Step], None] | None,
) -> dict[str, Any]:
    """The steps from ``start`` on, the exports, and the rename of ``partial`` to ``out``."""
    elapsed = compute_steps(ctx, query, store, start, key, out, policy, progress)
    try:
        store.update_meta(status="done", seconds=elapsed, steps=len(store))
        metrics = write_exports(
            partial,
            store,
            {"seconds": elapsed, "frames_per_s": (len(store) - start.steps) / max(elapsed, 1e-9)},
        )
    except KeyboardInterrupt:
        raise RunInterrupted(out, len(store)) from None  # every step is in: resume exports
    partial.rename(out)
    return metrics


def open_for_resume(
    store_dir: str | Path, ctx: LocalizeContext, seed: int, truncate: bool = True
) -> tuple[RunStore, Checkpoint, str]:
    """Open an interrupted run's store for appending, at its last checkpoint.

    Returns ``(store, checkpoint, why)``. The store is cut back to the checkpoint's steps (the
    steps after it are computed again, and come out the same). Without a usable checkpoint
    (none yet, a damaged one, or one ahead of what the store kept) the run starts again from
    step 0, which is exact too; ``why`` says which. A checkpoint made with another
    configuration or seed is refused (:class:`~vizloc.checkpoint.CheckpointMismatch`). With
    ``truncate=False`` the caller cuts the store (``store.truncate(checkpoint.steps)``) itself,
    e.g. after recording the new step count elsewhere.
    """
    store = RunStore.open(store_dir, writable=True)
    try:
        key = run_fingerprint(ctx, seed)
        why = "checkpoint"
        try:
            ckpt = load_checkpoint(store.path, key)
        except CheckpointMismatch:
            raise
        except InputError as exc:
            ckpt, why = None, f"damaged checkpoint ({exc.reason}): from step 0"
        if ckpt is None:
            why = why if why != "checkpoint" else "no checkpoint: from step 0"
            ckpt = initial_checkpoint(ctx, seed)
        elif ckpt.steps > len(store):
            why = (
                f"checkpoint at step {ckpt.steps} is ahead of the {len(store)} stored: from step 0"
            )
            ckpt = initial_checkpoint(ctx, seed)
        if ckpt.steps:
            # the last kept step must be the one the checkpoint followed
            last = store.read(ckpt.steps - 1, fields=())
            if int(last["step"]) != ckpt.steps - 1:
                raise StoreCorrupt(store.path, f"step {ckpt.steps - 1} is stored as {last['step']}")
        if truncate:
            store.truncate(ckpt.steps)
        return store, ckpt, why
    except BaseException:
        store.close()
        raise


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
