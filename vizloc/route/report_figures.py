"""Figures of a localization run as PNG bytes (matplotlib, Agg canvas, no pyplot state).

Each function takes arrays and returns the encoded PNG, so the report and the dashboard share
them (Schlachtman 2010, figs. 25-30):

* :func:`error_figure`: absolute error per step, tolerance band ``[0, tol]``, convergence step,
  and a zoomed panel of the steps after convergence;
* :func:`scores_figure`: K(t) of every key frame as an image (steps on x, key frames on y, NaN
  = not scored in grey), estimate and truth in key-frame coordinates
  ``j(s) = interp(s, keyframe_s_m, 0..M-1)`` (:func:`keyframe_coordinate`);
* :func:`kt_lines_figure`: one K(t) curve per key frame (the thesis's fig. 25, few key frames);
* :func:`filter_figure`: particle spread and ESS per step, resampling and injection as ticks;
* :func:`snapshot_figure`: histogram of particle arc length along the route, bars coloured by
  their summed normalised weight ``w_i = exp(l_i - max l) / sum``, truth and estimate marked.

Figures are built on ``matplotlib.figure.Figure`` with its own Agg canvas, so they are safe to
draw from a worker thread and never touch a global backend.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure


def _png(fig: Figure, dpi: int) -> bytes:
    buf = io.BytesIO()
    FigureCanvasAgg(fig)  # attach the Agg canvas: no pyplot, no global backend state
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _new_figure(width_in: float = 10.0, height_in: float = 4.0) -> Figure:
    """A figure with fixed margins in inches (a layout engine would double the render time);
    two stacked panels get a 0.8 in gap for tick labels and a title."""
    bottom_in, top_in, gap_in = 0.65, 0.35, 0.8
    panel_in = max((height_in - bottom_in - top_in - gap_in) / 2.0, 0.5)
    fig = Figure(figsize=(width_in, height_in))
    fig.subplots_adjust(
        left=0.75 / width_in,
        right=1.0 - 0.25 / width_in,
        bottom=bottom_in / height_in,
        top=1.0 - top_in / height_in,
        hspace=gap_in / panel_in,
    )
    return fig


def error_figure(
    step: np.ndarray,
    error: np.ndarray,
    tolerance: float,
    unit: str,
    converged_at_step: int | None,
    dpi: int = 100,
) -> bytes:
    """Error graph (thesis fig. 30): ``error`` ``(T,)`` against ``step`` ``(T,)``, NaN = gap.

    With a convergence step, a second panel shows the steps after it at a scale set by the
    tolerance and the converged errors, when the search phase's errors (more than twice the
    99th percentile after convergence) would hide them.
    """
    after = error[converged_at_step:] if converged_at_step is not None else error[:0]
    after = after[np.isfinite(after)]
    finite = error[np.isfinite(error)]
    after_top = float(np.percentile(after, 99.0)) if after.size else 0.0
    zoom = after.size > 0 and after_top < 0.5 * float(np.max(finite))
    fig = _new_figure(10.0, 5.5 if zoom else 4.0)
    axes = fig.subplots(2, 1) if zoom else [fig.add_subplot()]
    for i, ax in enumerate(axes):
        ax.axhspan(0.0, tolerance, color="tab:green", alpha=0.2, label=f"tolerance {tolerance:g}")
        ax.plot(step, error, color="tab:blue", lw=0.8, label="absolute error")
        if converged_at_step is not None:
            ax.axvline(converged_at_step, color="tab:red", ls="--", lw=1.0, label="converged")
        ax.set_ylabel(f"error [{unit}]")
        ax.set_ylim(bottom=0.0)
        if i == 1:
            top = max(2.0 * tolerance, after_top * 1.1, 1e-9)
            assert converged_at_step is not None  # a zoom panel shows the steps after it
            last = step[-1] if step.size else 1
            ax.set_xlim(converged_at_step, max(last, converged_at_step + 1))  # one step wide
            ax.set_ylim(0.0, top)
            ax.set_title("after convergence", fontsize="medium")
    axes[0].set_title("Localization error")
    axes[-1].set_xlabel("step")
    axes[0].legend(loc="upper right", fontsize="small")
    return _png(fig, dpi)


def keyframe_coordinate(s_m: np.ndarray, keyframe_s_m: Sequence[float]) -> np.ndarray:
    """Fractional key-frame index ``(T,)`` of arc lengths ``s_m`` ``(T,)`` (NaN stays NaN)."""
    kf = np.asarray(keyframe_s_m, dtype=np.float64)
    order = np.argsort(kf, kind="stable")
    s = np.asarray(s_m, dtype=np.float64)
    out = np.interp(s, kf[order], order.astype(np.float64))
    out[~np.isfinite(s)] = np.nan
    return out


def scores_figure(
    scores: np.ndarray,
    rows_step: int,
    n_steps: int,
    estimate_kf: np.ndarray | None = None,
    truth_kf: np.ndarray | None = None,
    dpi: int = 100,
) -> bytes:
    """K(t) matrix (thesis fig. 25 as an image): ``scores`` ``(R, M)``, row r = steps
    ``[r * rows_step, (r + 1) * rows_step)``; estimate/truth ``(T,)`` in key-frame index units.
    """
    n_rows, n_kf = scores.shape
    fig = _new_figure(10.0, 5.0)
    ax = fig.add_subplot()
    finite = scores[np.isfinite(scores)]
    lo, hi = np.percentile(finite, [1.0, 99.0]) if finite.size else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1.0
    masked = np.ma.masked_invalid(scores.T)
    extent = (-0.5, n_rows * rows_step - 0.5, -0.5, n_kf - 0.5)
    image = ax.imshow(
        masked, origin="lower", aspect="auto", extent=extent, vmin=lo, vmax=hi,
        cmap=colormaps["viridis"].with_extremes(bad="0.85"), interpolation="nearest",
    )  # fmt: skip
    steps = np.arange(n_steps)
    if estimate_kf is not None:
        every = max(1, n_steps // 4000)  # dots, not a line: an unconverged estimate jumps
        ax.plot(steps[::every], estimate_kf[::every], ".", color="tab:red", ms=1.5,
                label="estimate")  # fmt: skip
    if truth_kf is not None:
        ax.plot(steps, truth_kf, color="white", lw=0.9, ls="--", label="truth")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("step" + (f" (blocks of {rows_step}, block maximum)" if rows_step > 1 else ""))
    ax.set_ylabel("key frame")
    ax.set_title("K(t) per key frame (grey: not scored)")
    fig.colorbar(image, ax=ax, label="K (higher = better match)")
    if estimate_kf is not None or truth_kf is not None:
        ax.legend(loc="upper left", fontsize="small")
    return _png(fig, dpi)


def kt_lines_figure(scores: np.ndarray, rows_step: int, dpi: int = 100) -> bytes:
    """One K(t) curve per key frame (thesis fig. 25): ``scores`` ``(R, M)`` as in
    :func:`scores_figure`."""
    fig = _new_figure()
    ax = fig.add_subplot()
    x = np.arange(scores.shape[0]) * rows_step
    for j in range(scores.shape[1]):
        ax.plot(x, scores[:, j], lw=0.8, label=f"key frame {j}")
    ax.set_xlabel("step")
    ax.set_ylabel("K(t)")
    ax.set_title("K(t) for each key frame")
    ax.legend(loc="upper right", fontsize="x-small", ncols=2)
    return _png(fig, dpi)


def filter_figure(
    step: np.ndarray,
    spread_m: np.ndarray,
    ess: np.ndarray,
    resampled: np.ndarray,
    injected: np.ndarray,
    converged_at_step: int | None,
    n_particles: int | None = None,
    dpi: int = 100,
) -> bytes:
    """Particle spread and ESS per step, all ``(T,)``; ticks mark resampling and injection."""
    fig = _new_figure(10.0, 5.0)
    fig.subplots_adjust(hspace=0.12)  # shared x: no tick labels between the panels
    ax_spread, ax_ess = fig.subplots(2, 1, sharex=True)
    ax_spread.plot(step, spread_m, color="tab:purple", lw=0.8)
    ax_spread.set_ylabel("spread [m]")
    ax_spread.set_title("Particle spread along the route and effective sample size")
    ax_ess.plot(step, ess, color="tab:orange", lw=0.8, label="ESS")
    if n_particles:
        ax_ess.axhline(n_particles, color="0.5", lw=0.6, ls=":", label=f"N = {n_particles}")
    ax_ess.set_ylim(bottom=0.0)
    top = float(np.nanmax(ess)) if np.isfinite(ess).any() else 1.0
    top = max(top, float(n_particles or 0), 1.0)
    rs = step[resampled.astype(bool)]
    inj = step[np.asarray(injected) > 0]
    ax_ess.plot(rs, np.full(rs.size, 0.02 * top), "|", color="tab:blue", ms=6, label="resampled")
    ax_ess.plot(inj, np.full(inj.size, 0.08 * top), "|", color="tab:red", ms=6, label="injected")
    for ax in (ax_spread, ax_ess):
        if converged_at_step is not None:
            ax.axvline(converged_at_step, color="tab:red", ls="--", lw=0.8)
    ax_ess.set_xlabel("step")
    ax_ess.set_ylabel("ESS")
    ax_ess.legend(loc="upper right", fontsize="x-small", ncols=4)
    return _png(fig, dpi)


def _histogram_panel(
    ax: Any,
    s: np.ndarray,
    w: np.ndarray,
    span_m: tuple[float, float],
    bins: int,
    marks: tuple[np.ndarray, float | None, float | None],
) -> None:
    """Histogram of ``s`` ``(N,)`` on ``span_m``, bars coloured by weight / heaviest bin's."""
    edges = np.linspace(span_m[0], span_m[1], bins + 1)
    counts, _ = np.histogram(s, bins=edges)
    share, _ = np.histogram(s, bins=edges, weights=w)
    top = float(share.max())
    colours = colormaps["viridis"](share / top if top > 0 else share)
    ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=colours, edgecolor="none")
    kf, estimate_s_m, truth_s_m = marks
    kf = kf[(kf >= span_m[0]) & (kf <= span_m[1])]
    if kf.size:
        ax.plot(kf, np.zeros(kf.size), "|", color="0.3", ms=5, label="key frames")
    if estimate_s_m is not None and math.isfinite(estimate_s_m):
        ax.axvline(estimate_s_m, color="tab:red", lw=1.2, label="estimate")
    if truth_s_m is not None and math.isfinite(truth_s_m):
        ax.axvline(truth_s_m, color="tab:green", lw=1.2, ls="--", label="truth")
    ax.set_xlim(*span_m)
    ax.set_ylabel("particles")


def _weighted_interval(
    s: np.ndarray, w: np.ndarray, q_lo: float, q_hi: float
) -> tuple[float, float]:
    """Weighted quantiles ``q_lo``, ``q_hi`` of ``s`` ``(N,)`` with weights ``w`` summing to 1."""
    if s.size == 0:
        return 0.0, 0.0
    order = np.argsort(s, kind="stable")
    cdf = np.cumsum(w[order])
    lo, hi = np.interp([q_lo, q_hi], cdf, s[order])
    return float(lo), float(hi)


def snapshot_figure(
    s_m: np.ndarray,
    log_weights: np.ndarray,
    route_length_m: float,
    estimate_s_m: float | None = None,
    truth_s_m: float | None = None,
    keyframe_s_m: Sequence[float] = (),
    title: str = "",
    bins: int = 80,
    dpi: int = 100,
) -> bytes:
    """Particle snapshot (thesis figs. 26-29): histogram of particle arc length ``s_m``
    ``(N,)`` along ``[0, route_length_m]``, bars coloured by their share of the weights
    ``exp(log_weights)`` ``(N,)``; key frames as ticks, estimate and truth as lines.

    When the weighted cloud is narrow (its 5-95 % weighted interval ``[q05, q95]`` under an
    eighth of the route; injected outliers do not count) a second panel zooms to that
    interval padded by ``max((q95 - q05) / 2, 1 m)`` on each side.
    """
    s = np.asarray(s_m, dtype=np.float64)
    lw = np.asarray(log_weights, dtype=np.float64)
    w = np.exp(lw - np.max(lw)) if lw.size and np.isfinite(lw).any() else np.ones_like(s)
    w = np.where(np.isfinite(w), w, 0.0)
    w = w / w.sum() if w.sum() > 0 else np.full_like(s, 1.0 / max(s.size, 1))
    length = max(route_length_m, 1e-9)
    lo, hi = _weighted_interval(s, w, 0.05, 0.95)
    zoom = s.size > 0 and hi - lo < length / 8.0
    fig = _new_figure(5.0, 4.6 if zoom else 3.2)
    axes = fig.subplots(2, 1) if zoom else [fig.add_subplot()]
    marks = (np.asarray(keyframe_s_m, dtype=np.float64), estimate_s_m, truth_s_m)
    _histogram_panel(axes[0], s, w, (0.0, length), bins, marks)
    if zoom:
        pad = max(0.5 * (hi - lo), 1.0)
        _histogram_panel(axes[1], s, w, (lo - pad, hi + pad), 40, marks)
        axes[1].set_title("zoom on the particle cloud", fontsize="small")
    mappable = ScalarMappable(norm=Normalize(0.0, 1.0), cmap="viridis")
    fig.colorbar(mappable, ax=axes, label="bin weight / heaviest bin")
    axes[-1].set_xlabel("arc length along route [m]")
    axes[0].set_title(title, fontsize="medium")
    axes[0].legend(loc="upper right", fontsize="x-small")
    return _png(fig, dpi)
