"""Accuracy of a localization run: errors, convergence, trajectory export (CSV, TUM) and ATE.

Summaries
    A run has one absolute error per step, ``e_k`` (frames when truth is the frame index, metres
    along the route when truth comes from a track), NaN where the step has no truth. Steps
    without truth are excluded from every statistic and counted in ``frames_without_truth``.
    The filter's own flag (it uses no truth) gives the convergence step
    ``k_c = min{k : converged_k}``. ``fraction_within_tolerance`` is
    ``#{k : e_k <= tol} / #{k : e_k finite}`` over the whole run; the ``_after_convergence``
    numbers use only the steps ``k >= k_c`` (None when the filter never converged). A baseline
    without a convergence notion (argmax-K best match, SeqSLAM) counts as converged at step 0.

Trajectory files
    CSV: a header ``t_s,x_m,y_m,yaw_rad[,extra...]`` and one row per pose.
    TUM (the format of the TUM RGB-D benchmark, read by evo's ``evo_ape tum``): one pose per
    line, ``timestamp tx ty tz qx qy qz qw`` separated by single spaces, ``#`` starts a comment.
    Poses here are planar, so ``tz = 0`` and the unit quaternion is the yaw about +z:
    ``(qx, qy, qz, qw) = (0, 0, sin(yaw/2), cos(yaw/2))``.

Absolute trajectory error (Sturm et al., IROS 2012; Umeyama, TPAMI 1991, without scale)
    ``ATE = sqrt(mean_k ||p_k - (R q_k + t)||^2)`` with ``p`` the truth, ``q`` the estimate and
    ``(R, t)`` the rigid 2-D motion minimising it (Kabsch: ``H = Q_c^T P_c = U S V^T``,
    ``R = V diag(1, det(V U^T)) U^T``, ``t = mean(p) - R mean(q)``).
"""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import ConfigError, InputError
from vizloc.run.store import RunStore

ERROR_UNITS = ("frames", "m")

#: Scalar step fields gathered by :func:`read_series` (name, dtype, fill for None).
_SCALARS: tuple[tuple[str, Any, Any], ...] = (
    ("step", np.int64, -1),
    ("frame_index", np.int64, -1),
    ("t_s", np.float64, np.nan),
    ("estimate_s_m", np.float64, np.nan),
    ("estimate_yaw_rad", np.float64, np.nan),
    ("estimate_frame", np.float64, np.nan),
    ("spread_m", np.float64, np.nan),
    ("ess", np.float64, np.nan),
    ("resampled", np.bool_, False),
    ("injected", np.int64, 0),
    ("converged", np.bool_, False),
    ("localization", np.dtype("<U9"), ""),
    ("outside_map", np.bool_, False),
    ("standing", np.bool_, False),
    ("truth_s_m", np.float64, np.nan),
    ("truth_frame", np.float64, np.nan),
    ("error", np.float64, np.nan),
)


# --------------------------------------------------------------------------- summaries


def _stat(values: np.ndarray, fn: str) -> float | None:
    if values.size == 0:
        return None
    if fn == "p90":
        return float(np.percentile(values, 90.0))
    return float(getattr(np, fn)(values))


def _stats(errors: np.ndarray, suffix: str) -> dict[str, float | None]:
    return {
        f"median_error{suffix}": _stat(errors, "median"),
        f"mean_error{suffix}": _stat(errors, "mean"),
        f"p90_error{suffix}": _stat(errors, "p90"),
        f"max_error{suffix}": _stat(errors, "max"),
    }


def _check_summary_args(
    error: np.ndarray, tolerance: float, unit: str | None, frame_index: np.ndarray | None
) -> None:
    if error.ndim != 1:
        raise ConfigError("error", f"must be a 1-D array of per-step errors, got {error.shape}")
    if not (math.isfinite(tolerance) and tolerance >= 0.0):
        raise ConfigError("tolerance", f"must be a finite number >= 0, got {tolerance}")
    if unit is not None and unit not in ERROR_UNITS:
        raise ConfigError("error_unit", f"must be one of {ERROR_UNITS} or None, got {unit!r}")
    if frame_index is not None and frame_index.shape != error.shape:
        raise ConfigError(
            "frame_index", f"shape {frame_index.shape} differs from error {error.shape}"
        )


def _summary(
    error: np.ndarray, start: int | None, tolerance: float, unit: str | None, frame: np.ndarray
) -> dict[str, Any]:
    has_truth = np.isfinite(error)
    within = has_truth & (error <= tolerance)
    n_truth = int(has_truth.sum())
    out: dict[str, Any] = {
        "frames": int(error.size),
        "frames_with_truth": n_truth,
        "frames_without_truth": int(error.size) - n_truth,
        "error_unit": unit,
        "tolerance": float(tolerance),
        "converged_at_step": start,
        "converged_at_frame": None if start is None else int(frame[start]),
        "fraction_within_tolerance": float(within.sum()) / n_truth if n_truth else None,
    }
    out.update(_stats(error[has_truth], ""))
    if start is None:
        after_truth = np.zeros(0, dtype=bool)
        out["fraction_within_tolerance_after_convergence"] = None
        out["frames_with_truth_after_convergence"] = 0
    else:
        after_truth = has_truth[start:]
        n_after = int(after_truth.sum())
        out["frames_with_truth_after_convergence"] = n_after
        out["fraction_within_tolerance_after_convergence"] = (
            float(within[start:].sum()) / n_after if n_after else None
        )
    after = error[start:][after_truth] if start is not None else np.zeros(0)
    out.update(_stats(after, "_after_convergence"))
    return out


def summarize_visual(
    error: np.ndarray,
    converged: np.ndarray,
    tolerance: float,
    unit: str | None,
    frame_index: np.ndarray | None = None,
) -> dict[str, Any]:
    """Summarise a filter run from per-step arrays.

    Parameters
    ----------
    error: ``(T,)`` absolute error per step in ``unit``; NaN (or None) where there is no truth.
    converged: ``(T,)`` bool, the filter's own convergence flag per step.
    tolerance: an error at or below it counts as correct (same unit as ``error``).
    unit: ``"frames"``, ``"m"`` or None (no truth).
    frame_index: ``(T,)`` query frame index per step; ``converged_at_frame`` is read from it
        (without it the step index is used).

    Returns a JSON-able dict: ``frames``, ``frames_with_truth``, ``frames_without_truth``,
    ``converged_at_step``, ``converged_at_frame`` (None if never), ``fraction_within_tolerance``,
    ``fraction_within_tolerance_after_convergence``, ``median/mean/p90/max_error`` and the same
    four with ``_after_convergence``, ``tolerance``, ``error_unit``. Statistics over no steps
    are None.
    """
    err = np.asarray(error, dtype=np.float64)
    conv = np.asarray(converged, dtype=bool)
    idx = None if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    _check_summary_args(err, tolerance, unit, idx)
    if conv.shape != err.shape:
        raise ConfigError("converged", f"shape {conv.shape} differs from error {err.shape}")
    hits = np.flatnonzero(conv)
    start = int(hits[0]) if hits.size else None
    frame = np.arange(err.size, dtype=np.int64) if idx is None else idx
    return _summary(err, start, tolerance, unit, frame)


def single_frame_summary(
    error: np.ndarray,
    tolerance: float,
    unit: str | None,
    frame_index: np.ndarray | None = None,
) -> dict[str, Any]:
    """The numbers of :func:`summarize_visual` for a method without a convergence notion.

    Every step counts as converged, so ``converged_at_step`` is 0, ``converged_at_frame`` is
    the first frame index (0 without ``frame_index``) and the ``_after_convergence`` numbers
    equal the overall ones.
    """
    err = np.asarray(error, dtype=np.float64)
    idx = None if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    _check_summary_args(err, tolerance, unit, idx)
    frame = np.arange(err.size, dtype=np.int64) if idx is None else idx
    return _summary(err, 0 if err.size else None, tolerance, unit, frame)


# --------------------------------------------------------------------------- run series


@dataclass(frozen=True)
class RunSeries:
    """The per-step scalar fields of a run as arrays, plus an optional decimated K(t) matrix.

    ``scalars[name]`` is a ``(T,)`` array for every name in the step record's scalar fields
    (``step``, ``frame_index``, ``t_s``, ``estimate_s_m``, ``estimate_yaw_rad``,
    ``estimate_frame``, ``spread_m``, ``ess``, ``resampled``, ``injected``, ``converged``,
    ``truth_s_m``, ``truth_frame``, ``error``); None in a record becomes NaN (or -1/False/0).
    ``estimate_xy_m`` is ``(T, 2)``. ``scores`` is ``(R, M)`` float32: row r holds the largest
    K of each key frame over steps ``[r * rows_step, (r + 1) * rows_step)``, NaN where no step
    of the block scored that key frame; ``(0, M)`` when not requested.
    """

    scalars: dict[str, np.ndarray]
    estimate_xy_m: np.ndarray
    scores: np.ndarray
    rows_step: int

    def __len__(self) -> int:
        return int(self.estimate_xy_m.shape[0])


def read_series(store: RunStore, score_rows: int = 0) -> RunSeries:
    """Read every step of ``store`` once and gather the scalar fields into arrays.

    ``score_rows`` > 0 also gathers K(t) into at most that many rows (block maximum over
    consecutive steps, so a long run stays small); the key-frame count is ``meta["n_keyframes"]``.
    """
    n = len(store)
    cols = {name: np.full(n, fill, dtype=dtype) for name, dtype, fill in _SCALARS}
    xy = np.full((n, 2), np.nan)
    n_kf = int(store.meta.get("n_keyframes") or 0)
    rows_step = max(1, math.ceil(n / score_rows)) if score_rows > 0 and n else 1
    n_rows = math.ceil(n / rows_step) if score_rows > 0 and n_kf > 0 else 0
    scores = np.full((n_rows, n_kf), np.nan, dtype=np.float32)
    wanted = ("estimate_xy_m", "scored_idx", "scores") if n_rows else ("estimate_xy_m",)
    for k in range(n):
        rec = store.read(k, fields=wanted)
        for name, _dtype, _fill in _SCALARS:
            value = rec.get(name)
            if value is not None:
                cols[name][k] = value
        if rec.get("estimate_xy_m") is not None:
            xy[k] = rec["estimate_xy_m"]
        if n_rows and rec.get("scored_idx") is not None:
            idx = np.asarray(rec["scored_idx"], dtype=np.int64)
            k_t = np.asarray(rec.get("scores", ()), dtype=np.float32)
            if k_t.shape != idx.shape or (idx.size and (idx.min() < 0 or idx.max() >= n_kf)):
                raise InputError(
                    store.path, f"step {k}: scored_idx/scores do not fit {n_kf} key frames"
                )
            row = scores[k // rows_step]
            row[idx] = np.fmax(row[idx], k_t)
    return RunSeries(scalars=cols, estimate_xy_m=xy, scores=scores, rows_step=rows_step)


def metrics_from_series(series: RunSeries, meta: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`summarize_visual` of a gathered run plus filter statistics (ESS, resampling)."""
    unit = meta.get("error_unit")
    tolerance = float(meta.get("tolerance") or 0.0)
    c = series.scalars
    out = summarize_visual(c["error"], c["converged"], tolerance, unit, c["frame_index"])
    ess = c["ess"][np.isfinite(c["ess"])]
    out["mean_ess"] = float(ess.mean()) if ess.size else None
    out["resampled_steps"] = int(c["resampled"].sum())
    out["injected_particles"] = int(c["injected"].sum())
    spread = c["spread_m"]
    out["final_spread_m"] = float(spread[-1]) if spread.size and np.isfinite(spread[-1]) else None
    return out


def metrics_from_store(store: RunStore) -> dict[str, Any]:
    """Read every step of a visual run once and summarise it (see :func:`summarize_visual`)."""
    return metrics_from_series(read_series(store), store.meta)


# --------------------------------------------------------------------------- trajectory files


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a fresh temp file beside ``path``, then rename it over ``path``.

    The temp file is created with mode 0o666 minus the umask (like ``open``), not mkstemp's
    0o600, so a report or trajectory is as readable as any other output.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _pose_arrays(
    t_s: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(xy_m, dtype=np.float64)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    if t.ndim != 1:
        raise ConfigError("t_s", f"must be 1-D, got shape {t.shape}")
    if xy.shape != (t.size, 2):
        raise ConfigError("xy_m", f"must have shape ({t.size}, 2), got {xy.shape}")
    if yaw.shape != t.shape:
        raise ConfigError("yaw_rad", f"must have shape ({t.size},), got {yaw.shape}")
    for name, arr in (("t_s", t), ("xy_m", xy), ("yaw_rad", yaw)):
        bad = np.flatnonzero(~np.isfinite(arr).reshape(t.size, -1).all(axis=1))
        if bad.size:
            raise ConfigError(name, f"non-finite value at row {int(bad[0])}")
    return t, xy, yaw


def _format_rows(table: np.ndarray, fmt: str, sep: str) -> str:
    """``table`` ``(N, C)`` as text lines, every cell ``fmt % value``."""
    line_fmt = sep.join([fmt] * table.shape[1]) + "\n"
    return "".join(line_fmt % tuple(row) for row in table.tolist())


def write_trajectory_csv(
    path: Path,
    t_s: np.ndarray,
    xy_m: np.ndarray,
    yaw_rad: np.ndarray,
    extra_columns: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write ``t_s,x_m,y_m,yaw_rad`` plus one column per ``extra_columns`` item, atomically.

    ``t_s`` ``(N,)``, ``xy_m`` ``(N, 2)``, ``yaw_rad`` ``(N,)``, each extra column ``(N,)``
    (numbers or bools; NaN is written as ``nan``; text columns, e.g. the localization state,
    are written as they are and may not hold a comma, a quote or a line break). Numbers use
    ``%.10g``.
    """
    t, xy, yaw = _pose_arrays(t_s, xy_m, yaw_rad)
    names = ["t_s", "x_m", "y_m", "yaw_rad"]
    columns = [t, xy[:, 0], xy[:, 1], yaw]
    for name, values in (extra_columns or {}).items():
        if not name or any(ch in name for ch in ',"\n\r') or name in names:
            raise ConfigError("extra_columns", f"bad or duplicate column name {name!r}")
        arr = np.asarray(values)
        if arr.shape != t.shape:
            raise ConfigError(f"extra_columns[{name!r}]", f"must have shape {t.shape}")
        names.append(name)
        if arr.dtype.kind in "UO":
            text = arr.astype(str)
            if any(any(ch in v for ch in ',"\n\r') for v in text.tolist()):
                raise ConfigError(f"extra_columns[{name!r}]", 'text may not hold , " or a newline')
            columns.append(text)
        else:
            columns.append(arr.astype(np.float64))
    text_cols = [i for i, c in enumerate(columns) if c.dtype.kind == "U"]
    if not text_cols:
        table = np.column_stack(columns) if t.size else np.zeros((0, len(names)))
        body = _format_rows(table, "%.10g", ",")
    else:
        # numbers through one format string, with "%s" in the text columns
        fmt = ",".join("%s" if i in text_cols else "%.10g" for i in range(len(columns))) + "\n"
        cols = [c.tolist() for c in columns]
        body = "".join(fmt % row for row in zip(*cols, strict=True))
    write_text_atomic(Path(path), ",".join(names) + "\n" + body)
    return Path(path)


def write_tum(path: Path, t_s: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray) -> Path:
    """Write planar poses in TUM format (``timestamp tx ty tz qx qy qz qw``), atomically.

    ``t_s`` ``(N,)`` seconds, ``xy_m`` ``(N, 2)``, ``yaw_rad`` ``(N,)`` counter-clockwise from
    +x. ``tz = 0`` and the quaternion is ``(0, 0, sin(yaw/2), cos(yaw/2))``. Values use
    ``%.9f``. ``evo_ape tum truth.tum est.tum --align`` reads the result.
    """
    t, xy, yaw = _pose_arrays(t_s, xy_m, yaw_rad)
    half = 0.5 * yaw
    zeros = np.zeros_like(t)
    # columns: t, x, y, z, qx, qy, qz, qw  -> N x 8
    table = np.column_stack([t, xy, zeros, zeros, zeros, np.sin(half), np.cos(half)])
    header = "# timestamp tx ty tz qx qy qz qw\n"
    write_text_atomic(Path(path), header + _format_rows(table, "%.9f", " "))
    return Path(path)


@dataclass(frozen=True)
class TumTrajectory:
    """TUM poses: ``t_s`` ``(N,)``, ``xyz_m`` ``(N, 3)``, ``quat_xyzw`` ``(N, 4)``."""

    t_s: np.ndarray
    xyz_m: np.ndarray
    quat_xyzw: np.ndarray

    @property
    def xy_m(self) -> np.ndarray:
        """``(N, 2)`` planar position."""
        return self.xyz_m[:, :2]

    @property
    def yaw_rad(self) -> np.ndarray:
        """``(N,)`` yaw about +z in (-pi, pi]: ``atan2(2(w z + x y), 1 - 2(y^2 + z^2))``."""
        x, y, z, w = self.quat_xyzw.T
        return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def read_tum(path: Path) -> TumTrajectory:
    """Read a TUM trajectory: 8 numbers a line, blank lines and ``#`` comments skipped.

    Raises :class:`InputError` naming the file and line of the first malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read TUM file: {exc}") from exc
    rows: list[list[float]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) != 8:
            raise InputError(path, f"expected 8 values, found {len(fields)}", line=lineno)
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise InputError(path, f"not a number in {line!r}", line=lineno) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(path, "non-finite value", line=lineno)
        rows.append(values)
    table = np.array(rows, dtype=np.float64).reshape(-1, 8)  # N x 8
    return TumTrajectory(t_s=table[:, 0], xyz_m=table[:, 1:4], quat_xyzw=table[:, 4:8])


# --------------------------------------------------------------------------- ATE


def align_rigid_2d(source_xy: np.ndarray, target_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``R`` ``(2, 2)`` and translation ``t`` ``(2,)`` minimising
    ``sum ||target - (R source + t)||^2`` (Kabsch/Umeyama without scale, ``det R = +1``).

    ``source_xy`` and ``target_xy`` are ``(N, 2)`` with N >= 1 (N = 1 gives ``R = I``).
    """
    src = np.asarray(source_xy, dtype=np.float64)
    dst = np.asarray(target_xy, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    h = (src - mu_s).T @ (dst - mu_d)  # 2 x 2 cross-covariance
    u, _s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return rot, mu_d - rot @ mu_s


def ate_rmse(est_xy: np.ndarray, truth_xy: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error (RMSE, metres) of ``est_xy`` ``(N, 2)`` against ``truth_xy``.

    Rows where either has a NaN are left out; ``align`` first applies the best rigid 2-D
    motion (:func:`align_rigid_2d`). Raises :class:`ConfigError` without a common valid row.
    """
    est = np.asarray(est_xy, dtype=np.float64)
    truth = np.asarray(truth_xy, dtype=np.float64)
    if est.ndim != 2 or est.shape[1] != 2 or est.shape != truth.shape:
        raise ConfigError("est_xy", f"shape {est.shape} must be (N, 2) like truth {truth.shape}")
    ok = np.isfinite(est).all(axis=1) & np.isfinite(truth).all(axis=1)
    if not ok.any():
        raise ConfigError("truth_xy", "no row where both trajectories are finite")
    est, truth = est[ok], truth[ok]
    if align:
        rot, trans = align_rigid_2d(est, truth)
        est = est @ rot.T + trans
    return float(np.sqrt(np.mean(np.sum((truth - est) ** 2, axis=1))))
