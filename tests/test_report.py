"""The run report and its figures, generated from a real RunStore filled with synthetic steps."""

from __future__ import annotations

import base64
import re
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.route.engine import Step
from vizloc.route.report import ReportConfig, render_report, snapshot_steps, write_report
from vizloc.route.report_figures import error_figure, keyframe_coordinate, snapshot_figure
from vizloc.run.metrics import metrics_from_store, read_series
from vizloc.run.store import RunStore

ROUTE_M = 200.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _meta(n_kf: int, with_truth: bool, query: str = "day_right") -> dict[str, Any]:
    return {
        "kind": "visual",
        "map": "gardens/day_left",
        "query": query,
        "scorer": "patch-sad",
        "particles": 200,
        "seed": 4,
        "error_unit": "m" if with_truth else None,
        "tolerance": 5.0 if with_truth else None,
        "n_keyframes": n_kf,
        "keyframe_s_m": np.linspace(0.0, ROUTE_M, n_kf).tolist(),
        "route_length_m": ROUTE_M,
        "config": {"scorer": "patch-sad", "filter": {"particles": 200, "speed_sigma_mps": 0.3}},
    }


def fill_run(
    path: Path,
    n_steps: int,
    n_kf: int,
    converge_at: int,
    with_truth: bool = True,
    n_particles: int = 200,
    query: str = "day_right",
) -> RunStore:
    """A store of ``n_steps`` engine Steps: uniform particles until ``converge_at``, then a
    cloud 2 m wide around the truth ``s = k`` m; all key frames scored before convergence,
    the 5 around the estimate after it."""
    rng = np.random.default_rng(11)
    store = RunStore.create(path, _meta(n_kf, with_truth, query))
    kf_s = np.linspace(0.0, ROUTE_M, n_kf)
    for k in range(n_steps):
        truth = float(k % ROUTE_M)
        converged = k >= converge_at
        if converged:
            s = rng.normal(truth + 0.5, 2.0, n_particles)
            est = truth + 0.5
            near = int(np.argmin(np.abs(kf_s - est)))
            idx = np.arange(max(0, near - 2), min(n_kf, near + 3), dtype=np.int32)
        else:
            s = rng.uniform(0.0, ROUTE_M, n_particles)
            est = truth + 60.0
            idx = np.arange(n_kf, dtype=np.int32)
        scores = np.exp(-0.5 * ((kf_s[idx] - truth) / 10.0) ** 2).astype(np.float32)
        order = np.argsort(-scores)[:3]
        particles = np.column_stack([s, np.full(n_particles, 1.2)]).astype(np.float32)
        step = Step(
            step=k,
            frame_index=k,
            t_s=0.1 * k,
            particles=particles,
            log_weights=np.full(n_particles, -np.log(n_particles), np.float32),
            estimate_s_m=est,
            estimate_xy_m=np.array([est, 0.0]),
            estimate_yaw_rad=0.0,
            estimate_frame=float(k),
            spread_m=2.0 if converged else 58.0,
            ess=float(n_particles) * (0.9 if k % 3 else 0.4),
            resampled=k % 3 == 0,
            injected=5 if k == converge_at + 2 else 0,
            converged=converged,
            scored_idx=idx,
            scores=scores,
            top_idx=idx[order],
            top_scores=scores[order],
            truth_s_m=truth if with_truth else None,
            truth_frame=float(k) if with_truth else None,
            error=abs(est - truth) if with_truth else None,
        )
        store.append(step.to_record(), compress=("particles",))
    return store


def _decode(raw: bytes) -> np.ndarray:
    """PNG bytes to ``(H, W, 3)`` pixels; fails the test if they are not a PNG."""
    assert raw.startswith(PNG_MAGIC)
    image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def _pngs(text: str) -> dict[str, np.ndarray]:
    """Every embedded image of the report by its alt text, decoded to pixels."""
    pattern = r'<img alt="([^"]*)" src="data:image/png;base64,([^"]+)">'
    return {
        alt: _decode(base64.b64decode(data, validate=True))
        for alt, data in re.findall(pattern, text)
    }


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, Any]]:
    run_dir = tmp_path_factory.mktemp("run")
    with fill_run(run_dir / "store", n_steps=60, n_kf=9, converge_at=20) as store:
        metrics = metrics_from_store(store)
        path = write_report(run_dir, store, metrics)
    assert path == run_dir / "report.html"
    assert sorted(p.name for p in run_dir.iterdir()) == ["report.html", "store"]
    return path.read_text(encoding="utf-8"), metrics


def test_report_embeds_every_figure_as_a_decodable_png(report: tuple[str, Any]) -> None:
    text = report[0]
    assert "<script" not in text and "<link" not in text and "http" not in text  # no fetches
    images = _pngs(text)
    assert text.count("<img ") == len(images) == 8
    snapshots = [alt for alt in images if alt.startswith("particle snapshot")]
    assert sorted(snapshots) == [f"particle snapshot at step {k}" for k in (0, 20, 30, 59)]
    for alt in ("error graph", "K(t) matrix", "K(t)", "particle spread and ESS"):
        assert alt in images
    assert images["error graph"].shape[:2] == (550, 1000)  # 10 x 5.5 in at 100 dpi
    assert images["K(t) matrix"].shape[:2] == (500, 1000)


def test_report_shows_the_metric_values(report: tuple[str, dict[str, Any]]) -> None:
    text, metrics = report
    assert metrics["converged_at_step"] == 20
    assert metrics["fraction_within_tolerance"] == pytest.approx(40 / 60)
    assert metrics["fraction_within_tolerance_after_convergence"] == 1.0
    assert metrics["median_error_after_convergence"] == pytest.approx(0.5)
    assert "<tr><th>fraction_within_tolerance</th><td>0.6667</td></tr>" in text
    assert "<tr><th>converged_at_step</th><td>20</td></tr>" in text
    assert "<tr><th>median_error_after_convergence</th><td>0.5</td></tr>" in text
    assert "<tr><th>max_error</th><td>60</td></tr>" in text


def test_report_lists_run_parameters_with_nested_keys(report: tuple[str, Any]) -> None:
    text = report[0]
    assert "<tr><th>config.filter.speed_sigma_mps</th><td>0.3</td></tr>" in text
    assert "<tr><th>keyframe_s_m</th><td>9 values, 0 … 200</td></tr>" in text


def test_run_without_truth_says_so_and_has_no_error_graph(tmp_path: Path) -> None:
    with fill_run(tmp_path / "store", 12, 5, converge_at=4, with_truth=False) as store:
        metrics = metrics_from_store(store)
        text = render_report(store, metrics)
    assert metrics["fraction_within_tolerance"] is None
    assert "no ground truth: no error graph" in text
    images = _pngs(text)
    assert "error graph" not in images
    assert "K(t) matrix" in images
    assert "<tr><th>median_error</th><td>—</td></tr>" in text


def test_strings_from_the_run_are_escaped(tmp_path: Path) -> None:
    query = "<script>alert('x')</script>&"
    with RunStore.create(tmp_path / "store", _meta(4, True, query)) as store:
        text = render_report(store, {"note": "<b>bold</b>"})
    assert "<script>" not in text
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;&amp;" in text
    assert "<b>" not in text and "&lt;b&gt;bold&lt;/b&gt;" in text


def test_report_of_an_empty_run_has_no_figures(tmp_path: Path) -> None:
    with RunStore.create(tmp_path / "store", _meta(4, True)) as store:
        text = render_report(store, metrics_from_store(store))
    assert "The run has no steps" in text
    assert _pngs(text) == {}


def test_rewriting_a_report_replaces_it_and_leaves_no_temp_file(tmp_path: Path) -> None:
    (tmp_path / "report.html").write_text("old")
    with RunStore.create(tmp_path / "store", _meta(3, True)) as store:
        write_report(tmp_path, store, {"frames": 0})
    assert (tmp_path / "report.html").read_text().startswith("<!doctype html>")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html", "store"]


def test_long_run_is_decimated_small_and_quick(tmp_path: Path) -> None:
    with fill_run(tmp_path / "store", 2400, 300, converge_at=2000, n_particles=50) as store:
        cfg = ReportConfig(max_score_rows=800)
        series = read_series(store, score_rows=cfg.max_score_rows)
        started = time.perf_counter()
        path = write_report(tmp_path, store, metrics_from_store(store), cfg, series)
        seconds = time.perf_counter() - started
    assert series.rows_step == 3
    assert series.scores.shape == (800, 300)
    assert path.stat().st_size < 5_000_000
    assert seconds < 10.0


def test_score_blocks_hold_the_block_maximum_and_nan_where_unscored(tmp_path: Path) -> None:
    with fill_run(tmp_path / "store", 10, 6, converge_at=4) as store:
        series = read_series(store, score_rows=5)
        k2, k3 = store.read(2), store.read(3)
        k8, k9 = store.read(8), store.read(9)
    assert series.rows_step == 2
    np.testing.assert_allclose(series.scores[1], np.fmax(k2["scores"], k3["scores"]))
    row = series.scores[4]
    scored = np.union1d(k8["scored_idx"], k9["scored_idx"])
    assert np.isfinite(row[scored]).all()
    assert np.isnan(np.delete(row, scored)).all()


def test_snapshot_steps_are_first_convergence_middle_last() -> None:
    assert snapshot_steps(100, 20) == [0, 20, 50, 99]
    assert snapshot_steps(100, None) == [0, 50, 99]
    assert snapshot_steps(1, 0) == [0]
    assert snapshot_steps(0, None) == []


def test_keyframe_coordinate_interpolates_arc_length() -> None:
    j = keyframe_coordinate(np.array([0.0, 15.0, 40.0, np.nan, 99.0]), [0.0, 10.0, 20.0, 40.0])
    np.testing.assert_allclose(j[:3], [0.0, 1.5, 3.0])
    assert np.isnan(j[3])
    assert j[4] == 3.0  # clamped at the last key frame


def test_chart_functions_return_pngs_of_the_requested_size() -> None:
    error = np.array([9.0, 4.0, np.nan, 1.0, 0.5])
    png = error_figure(np.arange(5), error, 2.0, "frames", None, dpi=50)
    assert _decode(png).shape[:2] == (200, 500)  # 10 x 4 in at 50 dpi, no zoom panel
    s = np.random.default_rng(0).normal(50.0, 1.0, 300)
    png = snapshot_figure(s, np.zeros(300), 100.0, estimate_s_m=50.0, truth_s_m=51.0, dpi=50)
    assert _decode(png).shape[:2] == (230, 250)  # 5 x 4.6 in: a narrow cloud adds the zoom panel


def test_an_error_figure_of_a_run_converged_at_its_last_step_is_drawn() -> None:
    # the "after convergence" panel of one step (its x range was empty: a warning, an error
    # under the test suite's settings, and a report that failed)
    error = np.array([40.0, 30.0, 20.0, 10.0, 0.5])
    png = error_figure(np.arange(5), error, 2.0, "frames", 4, dpi=50)
    assert _decode(png).shape[:2] == (275, 500)  # 10 x 5.5 in: with the zoom panel


def test_report_config_rejects_nonpositive_sizes() -> None:
    with pytest.raises(ConfigError) as info:
        ReportConfig(max_score_rows=0)
    assert info.value.field == "max_score_rows"
