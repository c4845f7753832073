"""The run report: one self-contained ``report.html`` with the thesis's figures for a run.

Sections: the run's status and step count; metrics table; its events (the automatic
bookmarks of :mod:`vizloc.run.events`); error graph (absent, and said so, when the run has no truth); K(t)
for every key frame (image; plus curves for few key frames); particle spread and ESS;
particle snapshots at the first step, the convergence step (the filter's own flag), the middle
and the last step; the run parameters (nested metadata as dotted keys). The figures come from
:mod:`vizloc.route.report_figures` as PNG bytes and are embedded as ``data:image/png;base64`` URIs,
so the file opens anywhere without a server or network.

Long runs stay small: the step records are read once (:func:`vizloc.run.metrics.read_series`) and
K(t) is reduced to at most ``ReportConfig.max_score_rows`` blocks of consecutive steps (block
maximum); every figure is a fixed number of pixels. Every string that reaches the HTML goes
through :func:`html.escape`; the file is written to a temp path and renamed over
``report.html``.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import ConfigError
from vizloc.route.events import visual_signals
from vizloc.route.report_figures import (
    error_figure,
    filter_figure,
    keyframe_coordinate,
    kt_lines_figure,
    scores_figure,
    snapshot_figure,
)
from vizloc.run.events import find_events
from vizloc.run.metrics import RunSeries, read_series, write_text_atomic
from vizloc.run.store import RunStore

REPORT_NAME = "report.html"


@dataclass(frozen=True)
class ReportConfig:
    """Sizes of the report's figures.

    max_score_rows: at most this many step blocks in the K(t) image (block maximum).
    max_kt_lines: draw the per-key-frame K(t) line plot only up to this many key frames.
    histogram_bins: bins of the particle snapshot histogram along the route.
    dpi: resolution of every PNG (a 10 x 4 inch figure is 1000 x 400 px at 100 dpi).
    """

    max_score_rows: int = 800
    max_kt_lines: int = 16
    histogram_bins: int = 80
    dpi: int = 100

    def __post_init__(self) -> None:
        for name in ("max_score_rows", "max_kt_lines", "histogram_bins", "dpi"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be >= 1, got {getattr(self, name)}")


def snapshot_steps(n_steps: int, converged_at_step: int | None) -> list[int]:
    """Steps to show as particle snapshots: first, convergence, middle and last (unique)."""
    if n_steps <= 0:
        return []
    picks = [0, n_steps // 2, n_steps - 1]
    if converged_at_step is not None:
        picks.append(min(max(converged_at_step, 0), n_steps - 1))
    return sorted(set(picks))


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if isinstance(value, list) and len(value) > 8:
        nums = [v for v in value if isinstance(v, int | float) and not isinstance(v, bool)]
        if len(nums) == len(value):
            return f"{len(value)} values, {min(nums):.4g} … {max(nums):.4g}"
        return f"{len(value)} items"
    if isinstance(value, dict | list):
        text = json.dumps(value, default=str)
        return text if len(text) <= 300 else text[:297] + "..."
    return str(value)


def _flatten(rows: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as dotted keys: ``{"filter": {"particles": 500}}`` -> ``filter.particles``."""
    out: dict[str, Any] = {}
    for key, value in rows.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, prefix=f"{name}."))
        else:
            out[name] = value
    return out


def _table(rows: Mapping[str, Any]) -> str:
    body = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>"
        for k, v in rows.items()
    )
    return f"<table>{body}</table>"


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _truth_kf(
    series: RunSeries, meta: Mapping[str, Any], kf_s: Sequence[float]
) -> np.ndarray | None:
    """Truth in key-frame index units: from ``truth_s_m``, else from ``truth_frame`` and an
    optional ``meta["keyframe_frame"]`` (map-source frame index of each key frame)."""
    c = series.scalars
    if np.isfinite(c["truth_s_m"]).any():
        return keyframe_coordinate(c["truth_s_m"], kf_s)
    kf_frame = meta.get("keyframe_frame")
    if kf_frame and np.isfinite(c["truth_frame"]).any():
        return keyframe_coordinate(c["truth_frame"], kf_frame)
    return None


def _snapshot_section(
    store: RunStore, meta: Mapping[str, Any], picks: list[int], cfg: ReportConfig
) -> str:
    route_m = float(meta.get("route_length_m") or 0.0)
    kf_s = list(meta.get("keyframe_s_m") or [])
    parts = []
    for k in picks:
        rec = store.read(k)
        particles = rec.get("particles")
        if particles is None or np.asarray(particles).ndim != 2:
            continue
        s = np.asarray(particles, dtype=np.float64)[:, 0]
        length = route_m if route_m > 0 else float(np.max(s, initial=1.0))
        ess = rec.get("ess")
        title = f"step {k}, frame {rec.get('frame_index')}" + (
            f", ESS {ess:.0f}" if isinstance(ess, int | float) else ""
        )
        png = snapshot_figure(
            s, np.asarray(rec.get("log_weights", np.zeros(s.size))), length,
            estimate_s_m=rec.get("estimate_s_m"), truth_s_m=rec.get("truth_s_m"),
            keyframe_s_m=kf_s, title=title, bins=cfg.histogram_bins, dpi=cfg.dpi,
        )  # fmt: skip
        parts.append(f"<figure>{_img(png, f'particle snapshot at step {k}')}</figure>")
    return '<div class="snapshots">' + "".join(parts) + "</div>"


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1050px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}th,td{padding:2px 10px;text-align:left;
border-bottom:1px solid #ddd;font-size:.9em}th{font-weight:600}img{max-width:100%}
.snapshots{display:flex;flex-wrap:wrap;gap:8px}.snapshots figure{margin:0;width:49%}
.note{background:#fff6d8;padding:.4em .8em;border-left:4px solid #e0b000}
"""


def _name(path: Any) -> str:
    """A file or folder's own name (the title never shows where it lies)."""
    return Path(str(path)).name if path else ""


def _without_paths(rows: Mapping[str, Any]) -> dict[str, Any]:
    """``rows`` with every absolute path replaced by its file name."""
    return {k: _name(v) if isinstance(v, str) and v.startswith("/") else v for k, v in rows.items()}


def _events_html(series: RunSeries, meta: Mapping[str, Any]) -> str:
    events = find_events(visual_signals(series, meta))
    if not events:
        return '<h2>Events</h2><p class="note">No events: the filter never localized.</p>'
    rows = "".join(
        f"<tr><td>{e.step}</td><td>{html.escape(e.kind)}</td><td>{html.escape(e.caption)}</td></tr>"
        for e in events
    )
    return f"<h2>Events</h2><table><tr><th>step</th><th>event</th><th></th></tr>{rows}</table>"


def render_report(
    store: RunStore,
    metrics: Mapping[str, Any],
    cfg: ReportConfig | None = None,
    series: RunSeries | None = None,
    hide_paths: bool = False,
) -> str:
    """The report of ``store`` as an HTML string (see the module docstring).

    ``series`` may be passed when the caller already read the store with
    ``read_series(store, score_rows=cfg.max_score_rows)``; otherwise it is read here.
    ``hide_paths``: the run parameters show file names instead of absolute paths (a report
    served to others); the title always names the query and the map by their own names.
    """
    cfg = cfg or ReportConfig()
    meta = store.meta
    if series is None:
        series = read_series(store, score_rows=cfg.max_score_rows)
    n = len(series)
    title = f"vizloc run report: {_name(meta.get('query'))} on {_name(meta.get('map'))}"
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"]
    out.append(f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>")
    status = html.escape(str(meta.get("status") or "unknown"))
    out.append(f"<p>status <b class='status'>{status}</b> · {n} steps</p>")
    out.append(f"<h2>Metrics</h2>{_table(metrics)}")
    if n:
        out.append(_events_html(series, meta))
    if n == 0:
        out.append('<p class="note">The run has no steps: no figures.</p>')
    else:
        hits = np.flatnonzero(series.scalars["converged"])
        conv = int(hits[0]) if hits.size else None
        out.append(_figures_html(store, series, meta, conv, cfg))
    params = _flatten(meta)
    out.append(f"<h2>Run parameters</h2>{_table(_without_paths(params) if hide_paths else params)}")
    out.append(f"<p>{n} steps.</p></body></html>\n")
    return "".join(out)


def _figures_html(
    store: RunStore,
    series: RunSeries,
    meta: Mapping[str, Any],
    conv: int | None,
    cfg: ReportConfig,
) -> str:
    c = series.scalars
    n = len(series)
    step = np.arange(n)
    out = ["<h2>Error</h2>"]
    unit = meta.get("error_unit")
    if unit is not None and np.isfinite(c["error"]).any():
        tol = float(meta.get("tolerance") or 0.0)
        png = error_figure(step, c["error"], tol, str(unit), conv, dpi=cfg.dpi)
        out.append(_img(png, "error graph"))
    else:
        out.append('<p class="note">This run has no ground truth: no error graph.</p>')
    out.append("<h2>K(t) for every key frame</h2>")
    kf_s = list(meta.get("keyframe_s_m") or [])
    if series.scores.size:
        est_kf = keyframe_coordinate(c["estimate_s_m"], kf_s) if kf_s else None
        truth_kf = _truth_kf(series, meta, kf_s) if kf_s else None
        png = scores_figure(series.scores, series.rows_step, n, est_kf, truth_kf, dpi=cfg.dpi)
        out.append(_img(png, "K(t) matrix"))
        if series.scores.shape[1] <= cfg.max_kt_lines:
            out.append(_img(kt_lines_figure(series.scores, series.rows_step, cfg.dpi), "K(t)"))
    else:
        out.append('<p class="note">No key-frame scores recorded.</p>')
    out.append("<h2>Particle spread and ESS</h2>")
    n_particles = meta.get("n_particles", meta.get("particles"))
    png = filter_figure(
        step, c["spread_m"], c["ess"], c["resampled"], c["injected"], conv,
        n_particles if isinstance(n_particles, int) else None, dpi=cfg.dpi,
    )  # fmt: skip
    out.append(_img(png, "particle spread and ESS"))
    out.append("<h2>Particle snapshots</h2>")
    out.append(_snapshot_section(store, meta, snapshot_steps(n, conv), cfg))
    return "".join(out)


def write_report(
    run_dir: Path,
    store: RunStore,
    metrics: Mapping[str, Any],
    cfg: ReportConfig | None = None,
    series: RunSeries | None = None,
    hide_paths: bool = False,
) -> Path:
    """Write ``run_dir/report.html`` atomically (temp file + rename) and return its path."""
    target = Path(run_dir) / REPORT_NAME
    write_text_atomic(target, render_report(store, metrics, cfg, series, hide_paths))
    return target
