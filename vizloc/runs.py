"""A visual localization run from start to finish: steps into a RunStore, then the exports.

A run folder holds::

    store/            the RunStore (every Step; see vizloc.store)
    trajectory.csv    t_s,x_m,y_m,yaw_rad plus step, frame_index, estimate_s_m, spread_m, ess,
                      converged, truth_s_m, error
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
import time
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
    localize,
    make_context,
    make_truth,
    run_fingerprint,
)
from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.keyframes import load_map
from vizloc.report import write_report
from vizloc.store import RunStore, StoreCorrupt, write_json_atomic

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
    extra = {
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
) -> dict[str, Any]:
    """Localize ``query`` against the map, writing the run folder ``out_dir`` atomically.

    Returns the run's metrics (also in ``out_dir/metrics.json``).
    """
    out = Path(out_dir)
    if out.exists():
        raise VizlocError(f"{out}: run folder already exists")
    if seed < 0:
        raise ConfigError("seed", "must be >= 0")
    cfg = cfg or LocalizeConfig()
    kmap = load_map(map_dir)
    ctx = make_context(
        kmap,
        cfg,
        make_truth(kmap, truth, tolerance),
        None if odometry is None else load_speed_csv(odometry),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.running-{int(time.time() * 1000)}")
    try:
        store = RunStore.create(tmp / STORE_DIR, run_meta(ctx, query, seed, map_dir))
        started = time.perf_counter()
        with store:
            for step in localize(ctx, query, seed=seed):
                store.append(step.to_record())
                if progress is not None:
                    progress(step)
            elapsed = time.perf_counter() - started
            store.update_meta(status="done", seconds=elapsed)
            metrics = write_exports(
                tmp,
                store,
                {"seconds": elapsed, "frames_per_s": len(store) / max(elapsed, 1e-9)},
            )
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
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
