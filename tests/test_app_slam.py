"""PF-SLAM runs in the dashboard API, against a real uvicorn server on a loopback port.

The log is a slice of the real CARMEN ``aces-corrected`` log (the first lines, gzipped into a
temp folder at test time: about 60 scans), uploaded like any drive.
"""

from __future__ import annotations

import functools
import gzip
import io
import itertools
import json
import shutil
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from helpers import poll, wait_status
from websockets.sync.client import connect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.io.datasets import datasets_root
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.replay import grid_at, grid_image, known_part
from vizloc.slam.synth import SynthConfig as SensorSynthConfig
from vizloc.slam.synth import write_sensor_drive

ACES = "carmen_2d_laser/aces-corrected.log.gz"
LINES = 1400  # ≈ 63 scans of aces
PARTICLES = 20


def carmen_slice(dest: Path, lines: int = LINES) -> Path:
    """The first ``lines`` lines of the real aces log, gzipped into ``dest``."""
    src = datasets_root() / ACES
    if not src.is_file():
        pytest.fail(f"{src} is missing: set VIZLOC_DATASETS (see shared/data/SOURCES.md)")
    out = dest / "aces-corrected-head.log.gz"
    with gzip.open(src, "rt") as fh, gzip.open(out, "wt") as w:
        w.writelines(itertools.islice(fh, lines))
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("slam-data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        yield srv


@pytest.fixture(scope="module")
def log_source(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    path = carmen_slice(tmp_path_factory.mktemp("carmen"))
    r = api.post(f"/api/sources?filename={path.name}", content=path.read_bytes())
    assert r.status_code == 201, r.text
    return r.json()


_wait = functools.partial(wait_status, timeout_s=120)


@pytest.fixture(scope="module")
def done_run(api: httpx.Client, log_source: dict[str, Any]) -> dict[str, Any]:
    body = {"kind": "slam", "source_id": log_source["id"], "n_particles": PARTICLES, "seed": 3}
    r = api.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    return _wait(api, f"/api/runs/{r.json()['id']}", ("done",))


def _png(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None, "not a PNG"
    return img


def test_a_carmen_log_upload_is_catalogued_as_a_slam_source(log_source: dict[str, Any]) -> None:
    assert log_source["kind"] == "slam"
    assert log_source["codec"] == "carmen"
    assert 55 <= log_source["frames"] <= 70  # scans in the slice
    assert log_source["width"] == 180  # beams
    assert log_source["has_track"]  # a corrected log carries its truth poses
    assert log_source["duration_s"] > 0


def test_a_slam_run_reads_steps_zero_k_and_last(
    api: httpx.Client, done_run: dict[str, Any], log_source: dict[str, Any]
) -> None:
    rid = done_run["id"]
    n = log_source["frames"]
    assert done_run["kind"] == "slam" and done_run["map_id"] is None
    assert done_run["steps"] == done_run["total"] == n
    m = done_run["metrics"]
    assert m["scans"] == n and m["ate_rmse_m"] is not None and m["ate_rmse_m"] < 0.5
    s0 = api.get(f"/api/runs/{rid}/steps/0").json()
    assert s0["kind"] == "slam" and s0["step"] == 0
    assert s0["pose"] == [0.0, 0.0, 0.0] and s0["dead_reckoning"] == [0.0, 0.0, 0.0]
    # truth is moved into the map frame at the first scan: there it is the origin too
    assert np.allclose(s0["truth_pose"], 0.0, atol=1e-9)
    assert len(s0["particles"]["x_m"]) == PARTICLES == s0["n_particles"]
    k = n // 2
    sk = api.get(f"/api/runs/{rid}/steps/{k}").json()
    last = api.get(f"/api/runs/{rid}/steps/{n - 1}").json()
    assert sk["step"] == k and last["step"] == n - 1
    for s in (sk, last):
        assert 1.0 <= s["ess"] <= PARTICLES
        assert s["error_m"] is not None and s["error_m"] < 0.5
        assert s["has_scan"] and s["grid_cell_m"] == pytest.approx(0.05)
        p = s["particles"]
        best = s["best_index"]
        # the estimate is the weighted mean around the densest particle (mode_mean)
        assert np.hypot(p["x_m"][best] - s["pose"][0], p["y_m"][best] - s["pose"][1]) < 0.4
        assert abs(p["yaw_rad"][best] - s["pose"][2]) < 0.2
    # the robot moved: the last pose is away from the start
    assert np.hypot(*last["pose"][:2]) > 1.0
    assert api.get(f"/api/runs/{rid}/steps/{n}").status_code == 404
    # the trajectory export has one row per step
    rows = api.get(f"/api/runs/{rid}/trajectory.tum").text.strip().splitlines()
    assert len([r for r in rows if not r.startswith("#")]) == n
    assert json.loads(api.get(f"/api/runs/{rid}/metrics.json").text)["scans"] == n
    final = _png(api.get(f"/api/runs/{rid}/grid.png").content)
    last_png = _png(api.get(f"/api/runs/{rid}/steps/{n - 1}/grid.png").content)
    assert np.array_equal(final, last_png)  # the export equals the rebuilt last step


def test_grid_png_at_step_k_differs_from_step_zero(api: httpx.Client, done_run: dict) -> None:
    rid = done_run["id"]
    k = done_run["steps"] // 2
    r0 = api.get(f"/api/runs/{rid}/steps/0/grid.png")
    rk = api.get(f"/api/runs/{rid}/steps/{k}/grid.png")
    assert r0.headers["content-type"] == "image/png"
    g0, gk = _png(r0.content), _png(rk.content)
    assert g0.ndim == 2 and g0.dtype == np.uint8
    rows, cols = (int(v) for v in rk.headers["X-Grid-Shape"].split(","))
    assert gk.shape == (rows, cols)
    # free (white), occupied (dark) and unknown (128) cells all appear
    assert (gk > 200).sum() > 1000 and (gk < 60).sum() > 100 and (gk == 128).sum() > 0
    if g0.shape == gk.shape:
        assert (g0 != gk).sum() > 1000
    known0 = int((g0 != 128).sum())
    known_k = int((gk != 128).sum())
    assert known_k > known0 * 1.2  # k steps mapped more of the building than the first scan
    # ?crop=1: the part with the known cells, placed by its own headers, the same pixels
    rc = api.get(f"/api/runs/{rid}/steps/{k}/grid.png?crop=1")
    gc = _png(rc.content)
    assert gc.shape[0] < gk.shape[0] or gc.shape[1] < gk.shape[1]
    assert int((gc != 128).sum()) == known_k
    cell = float(rk.headers["X-Grid-Cell"])
    ox, oy = (float(v) for v in rk.headers["X-Grid-Origin"].split(","))
    cx, cy = (float(v) for v in rc.headers["X-Grid-Origin"].split(","))
    c0, r0 = round((cx - ox) / cell), round((cy - oy) / cell)  # row 0 is the south edge
    top = gk.shape[0] - r0 - gc.shape[0]  # north-up images: count rows from the top
    assert np.array_equal(gk[top : top + gc.shape[0], c0 : c0 + gc.shape[1]], gc)


def test_grid_png_holds_exactly_the_rebuilt_grid_and_is_encoded_once_per_step(
    api: httpx.Client, server: LiveServer, done_run: dict[str, Any]
) -> None:
    rid = done_run["id"]
    store = RunStore.open(Path(server.settings.data_dir) / "runs" / rid / "store")
    gcfg = GridConfig(**store.meta["config"]["grid"])
    cache = server.app.state.vizloc.images
    with store:
        for k in (0, done_run["steps"] // 3, done_run["steps"] - 1):
            grid = grid_at(store, k)
            for crop, part in ((False, grid), (True, known_part(grid))):
                url = f"/api/runs/{rid}/steps/{k}/grid.png?crop={int(crop)}"
                first = api.get(url)
                hits = cache.stats()["hits"]
                again = api.get(url)
                assert cache.stats()["hits"] == hits + 1  # the second answer is the kept bytes
                assert again.content == first.content
                same = {k: v for k, v in again.headers.items() if k != "date"}
                assert same == {k: v for k, v in first.headers.items() if k != "date"}
                # lossless: every pixel is the look-up image of the rebuilt grid
                assert np.array_equal(_png(first.content), grid_image(part, gcfg)), (k, crop)
                rows, cols = part.shape
                assert first.headers["X-Grid-Shape"] == f"{rows},{cols}"


def test_scan_endpoints_are_in_the_map_frame(api: httpx.Client, done_run: dict) -> None:
    rid = done_run["id"]
    k = done_run["steps"] // 2
    step = api.get(f"/api/runs/{rid}/steps/{k}?particles=false").json()
    scan = api.get(f"/api/runs/{rid}/steps/{k}/scan").json()
    assert scan["origin"] == pytest.approx(step["pose"])
    ends = np.asarray(scan["endpoints_xy_m"])
    hit = np.asarray(scan["hit"])
    assert ends.shape == (180, 2) and hit.shape == (180,) and hit.sum() > 100
    # each hit lies on an occupied cell (or next to one) of the grid of that step
    rk = api.get(f"/api/runs/{rid}/steps/{k}/grid.png")
    grid = _png(rk.content)
    ox, oy = (float(v) for v in rk.headers["X-Grid-Origin"].split(","))
    cell = float(rk.headers["X-Grid-Cell"])
    col = np.floor((ends[hit, 0] - ox) / cell).astype(int)
    row = grid.shape[0] - 1 - np.floor((ends[hit, 1] - oy) / cell).astype(int)  # north up
    dark = cv2.erode(grid, np.ones((3, 3), np.uint8)) < 100  # within one cell of occupied
    assert dark[row, col].mean() > 0.9


def test_series_hold_ess_and_the_three_trajectories(api: httpx.Client, done_run: dict) -> None:
    rid = done_run["id"]
    s = api.get(f"/api/runs/{rid}/series").json()
    n = done_run["steps"]
    assert s["kind"] == "slam" and s["steps"] == n
    for name in ("ess", "resampled", "error_m", "slam", "dr", "truth"):
        assert len(s[name]) == n, name
    assert s["slam"][0] == [0.0, 0.0] and s["dr"][0] == [0.0, 0.0]
    last = api.get(f"/api/runs/{rid}/steps/{n - 1}?particles=false").json()
    assert s["slam"][-1] == pytest.approx(last["pose"][:2])
    assert s["dr"][-1] == pytest.approx(last["dead_reckoning"][:2])
    assert s["truth"][-1] == pytest.approx(last["truth_pose"][:2])
    assert all(1.0 <= e <= PARTICLES + 1e-9 for e in s["ess"])


def test_particles_bin_of_a_slam_step(api: httpx.Client, done_run: dict) -> None:
    rid = done_run["id"]
    r = api.get(f"/api/runs/{rid}/steps/5/particles.bin")
    assert r.headers["X-Columns"] == "x_m,y_m,yaw_rad,log_w"
    table = np.frombuffer(r.content, dtype="<f4").reshape(-1, 4)
    js = api.get(f"/api/runs/{rid}/steps/5").json()["particles"]
    assert table.shape == (PARTICLES, 4)
    assert np.allclose(table[:, 0], js["x_m"], atol=1e-4)
    assert np.allclose(table[:, 3], js["log_w"], atol=1e-4)


def test_a_paused_slam_run_steps_one_at_a_time_and_streams_live(
    api: httpx.Client, server: LiveServer, log_source: dict[str, Any]
) -> None:
    body = {
        "kind": "slam",
        "source_id": log_source["id"],
        "n_particles": 10,
        "start_paused": True,
        "odometry_noise": {"sigma_xy_m": 0.02, "sigma_yaw_rad": 0.01},
    }
    rid = api.post("/api/runs", json=body).json()["id"]
    run = _wait(api, f"/api/runs/{rid}", ("paused",))
    assert run["steps"] == 0
    for expect in (1, 2, 3):
        r = api.post(f"/api/runs/{rid}/step")
        assert r.status_code == 200, r.text
        assert r.json()["steps"] == expect
        assert api.get(f"/api/runs/{rid}").json()["steps"] == expect
    assert api.get(f"/api/runs/{rid}/steps/2").status_code == 200
    assert api.get(f"/api/runs/{rid}/steps/3").status_code == 404
    ws_url = server.url.replace("http", "ws") + f"/api/runs/{rid}/live"
    with connect(ws_url) as ws:
        first = [json.loads(ws.recv(timeout=10)) for _ in range(4)]
        steps = [m for m in first if m["type"] == "step"]
        assert [m["step"] for m in steps] == [0, 1, 2]
        assert all(m["kind"] == "slam" and len(m["pose"]) == 3 for m in steps)
        assert api.post(f"/api/runs/{rid}/resume").status_code == 200
        api.post(f"/api/runs/{rid}/pause")
        paused_at = api.get(f"/api/runs/{rid}").json()["steps"]
        api.post(f"/api/runs/{rid}/cancel")
        done = _wait(api, f"/api/runs/{rid}", ("interrupted",))
        assert done["steps"] >= paused_at >= 3
        seen = [m["step"] for m in steps]
        while True:
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "step":
                seen.append(m["step"])
            elif m["status"] == "interrupted":
                break
    assert seen == list(range(done["steps"]))
    # an interrupted run keeps and exports the steps it computed
    tum = api.get(f"/api/runs/{rid}/trajectory.tum").text.strip().splitlines()
    assert len([r for r in tum if not r.startswith("#")]) == done["steps"]


def test_a_cancelled_slam_run_resumes_to_the_uninterrupted_bytes(
    api: httpx.Client, server: LiveServer, log_source: dict[str, Any]
) -> None:
    """Cancel mid-run (it checkpoints where it stopped), resume: the store and the exports
    are byte-identical to the same run never interrupted."""
    body = {
        "kind": "slam",
        "source_id": log_source["id"],
        "n_particles": 10,
        "seed": 4,
        "odometry_noise": {"sigma_xy_m": 0.02, "sigma_yaw_rad": 0.01},
    }
    rid = api.post("/api/runs", json={**body, "delay_s": 0.05}).json()["id"]
    url = f"/api/runs/{rid}"
    poll(api, url, lambda b: b["steps"] >= 5)
    assert api.post(f"{url}/cancel").status_code == 200
    cut = _wait(api, url, ("interrupted",))
    assert 5 <= cut["steps"] < cut["total"]
    assert api.post(f"{url}/resume").status_code == 200
    done = _wait(api, url, ("done", "failed"))
    assert done["status"] == "done" and done["steps"] == done["total"]
    ref = api.post("/api/runs", json=body).json()["id"]
    assert _wait(api, f"/api/runs/{ref}", ("done", "failed"))["status"] == "done"
    runs = Path(server.settings.data_dir) / "runs"
    for name in ("store/steps.dat", "store/steps.idx", "trajectory.tum"):
        assert (runs / rid / name).read_bytes() == (runs / ref / name).read_bytes(), name


def test_bad_logs_are_refused_with_a_reason_and_leave_nothing(
    api: httpx.Client, server: LiveServer, tmp_path: Path
) -> None:
    before = api.get("/api/sources").json()
    bad_line = carmen_slice(tmp_path, 200).read_bytes()
    lines = gzip.decompress(bad_line).decode().splitlines(keepends=True)
    flaser = next(i for i, line in enumerate(lines) if line.startswith("FLASER"))
    parts = lines[flaser].split()
    parts[5] = "x0.7"  # a range that is not a number
    lines[flaser] = " ".join(parts) + "\n"
    cases = {
        "broken.log": ("".join(lines).encode(), f"broken.log:{flaser + 1}: FLASER range"),
        "empty-scans.log": (b"PARAM robot_x 0\nODOM 0 0 0 0 0 0 1.0 host 1.0\n", "no FLASER"),
        "noise.npz": (b"this is not an npz", "not a readable npz"),
        "trunc.log.gz": (bad_line[: len(bad_line) // 2], "trunc.log.gz"),
    }
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("drive/vehicle.toml", "not = [valid toml\n")
        zf.writestr("drive/lidar.csv", "t_s,r_0\n0,1\n")
    cases["sensor.zip"] = (buf.getvalue(), "sensor.zip/vehicle.toml")
    for name, (data, reason) in cases.items():
        r = api.post(f"/api/sources?filename={name}", content=data)
        assert r.status_code == 422, (name, r.text)
        assert reason in r.json()["detail"], (name, r.json())
        assert str(server.settings.data_dir) not in r.json()["detail"]
    assert api.get("/api/sources").json() == before
    uploads = Path(server.settings.data_dir) / "uploads"
    assert list(uploads.iterdir()) == []


def test_a_zip_of_the_seed_sensor_folder_is_a_slam_source(
    api: httpx.Client, tmp_path: Path
) -> None:
    drive = write_sensor_drive(tmp_path / "drive", seed=1, duration_s=3.0)
    shutil.rmtree(drive / "stereo")  # not needed by SLAM; keeps the upload small
    archive = shutil.make_archive(str(tmp_path / "sensor"), "zip", tmp_path, "drive")
    r = api.post("/api/sources?filename=sensor.zip", content=Path(archive).read_bytes())
    assert r.status_code == 201, r.text
    src = r.json()
    assert src["kind"] == "slam" and src["codec"] == "sensor_csv" and src["has_track"]
    assert src["frames"] >= 20


def test_slam_run_parameters_are_validated_naming_the_field(
    api: httpx.Client, log_source: dict[str, Any]
) -> None:
    sid = log_source["id"]
    cases = [
        ({"kind": "slam", "source_id": sid, "n_particles": 0}, "particles"),
        ({"kind": "slam", "source_id": sid, "seed": -1}, "seed"),
        ({"kind": "slam", "source_id": sid, "odometry_noise": {"sigma_xy_m": -1}}, "sigma_xy_m"),
        ({"kind": "slam", "source_id": sid, "particle": 5}, "particle"),
        ({"kind": "slam", "source_id": sid, "params": {"grid": {"cel_m": 1}}}, "params.grid.cel_m"),
        ({"kind": "slam", "source_id": sid, "params": {"beta": -1.0}}, "params.beta"),
    ]
    for body, field in cases:
        r = api.post("/api/runs", json=body)
        assert r.status_code == 422, (body, r.text)
        assert field in json.dumps(r.json()["detail"]), (body, r.json())
    assert api.post("/api/runs", json={"kind": "slam", "source_id": "src-nope"}).status_code == 404
    # a SLAM log is not a drive video, and a visual run's routes refuse a SLAM run
    r = api.post("/api/runs", json={"map_id": "map-nope", "query_id": sid})
    assert r.status_code == 404  # the map is looked up first
    r = api.post("/api/maps", json={"source_id": sid})
    assert r.status_code == 422 and "SLAM log" in r.json()["detail"]


def test_openapi_documents_the_slam_routes(api: httpx.Client) -> None:
    spec = api.get("/openapi.json").json()
    paths = spec["paths"]
    for path in ("/api/runs/{run_id}/steps/{k}/grid.png", "/api/runs/{run_id}/steps/{k}/scan"):
        responses = paths[path]["get"]["responses"]
        assert {"200", "404", "409"} <= set(responses), path
    body = paths["/api/runs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert "SlamRunCreate" in json.dumps(body) and "RunCreate" in json.dumps(body)
    assert "SlamStepOut" in json.dumps(paths["/api/runs/{run_id}/steps/{k}"]["get"])


def test_the_demo_includes_a_finished_slam_run_on_the_sensor_drive(tmp_path: Path) -> None:
    from vizloc.synth.drive import SynthConfig, generate_drive

    drive = tmp_path / "drive"
    generate_drive(drive, SynthConfig(duration_s=4, fps=8, width_px=128, height_px=96))
    write_sensor_drive(drive / "slam", duration_s=4.0, cfg=SensorSynthConfig(stereo=False))
    settings = Settings(data_dir=tmp_path / "data", viser=False)
    with LiveServer(settings, demo_drive=drive) as srv, httpx.Client(base_url=srv.url) as api:
        deadline = time.monotonic() + 120
        while True:
            runs = api.get("/api/runs").json()
            slam = [r for r in runs if r["kind"] == "slam"]
            if slam and slam[0]["status"] == "done":
                break
            assert not slam or slam[0]["status"] != "failed", slam
            assert time.monotonic() < deadline, runs
            time.sleep(0.2)
        run = slam[0]
        src = api.get(f"/api/sources/{run['query_id']}").json()
        assert src["kind"] == "slam" and src["codec"] == "sensor_csv"
        assert run["steps"] == src["frames"] >= 30
        assert run["metrics"]["ate_rmse_m"] < 0.2  # the simulated drive has truth everywhere
        assert run["config"]["odometry_noise"]["sigma_yaw_rad"] > 0  # dead reckoning drifts
        k = run["steps"] - 1
        assert api.get(f"/api/runs/{run['id']}/steps/{k}/grid.png").status_code == 200
        kinds = sorted(s["kind"] for s in api.get("/api/sources").json())
        assert kinds == ["slam", "video", "video"]


def test_a_catalogue_from_before_slam_runs_is_migrated_keeping_its_runs(tmp_path: Path) -> None:
    import sqlite3

    from app.catalog import Catalog

    path = tmp_path / "catalog.sqlite"
    old = """
    CREATE TABLE sources (id TEXT PRIMARY KEY, name TEXT NOT NULL, kind TEXT NOT NULL,
      path TEXT NOT NULL, track_path TEXT, frames INTEGER NOT NULL, fps REAL NOT NULL,
      width INTEGER NOT NULL, height INTEGER NOT NULL, duration_s REAL NOT NULL,
      codec TEXT NOT NULL, bytes INTEGER NOT NULL, created_at REAL NOT NULL);
    CREATE TABLE maps (id TEXT PRIMARY KEY, source_id TEXT NOT NULL REFERENCES sources(id),
      status TEXT NOT NULL, path TEXT NOT NULL, frames_read INTEGER NOT NULL DEFAULT 0,
      frames_total INTEGER NOT NULL DEFAULT 0, keyframes INTEGER NOT NULL DEFAULT 0,
      config_json TEXT NOT NULL, error TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL);
    CREATE TABLE runs (id TEXT PRIMARY KEY, map_id TEXT NOT NULL REFERENCES maps(id),
      query_id TEXT NOT NULL REFERENCES sources(id), status TEXT NOT NULL, path TEXT NOT NULL,
      steps INTEGER NOT NULL DEFAULT 0, total INTEGER NOT NULL DEFAULT 0, truth TEXT,
      seed INTEGER NOT NULL, config_json TEXT NOT NULL, metrics_json TEXT, error TEXT,
      created_at REAL NOT NULL, updated_at REAL NOT NULL, started_at REAL, finished_at REAL);
    INSERT INTO sources VALUES ('src-1', 'q.mp4', 'video', '/x', NULL, 9, 8, 4, 3, 1, 'h264', 1, 1);
    INSERT INTO maps VALUES ('map-1', 'src-1', 'done', '/m', 9, 9, 3, '{}', NULL, 1, 1);
    INSERT INTO runs VALUES ('run-1', 'map-1', 'src-1', 'done', '/r', 9, 9, 'track', 0, '{}',
      '{"median_error": 1.5}', NULL, 1, 1, NULL, NULL);
    """
    with sqlite3.connect(path) as db:
        db.executescript(old)
    cat = Catalog(path)
    run = cat.get_run("run-1")
    assert run is not None
    assert run["kind"] == "visual" and run["map_id"] == "map-1"
    assert run["metrics"] == {"median_error": 1.5} and run["steps"] == 9
    cat.add_run(
        id="run-2",
        kind="slam",
        map_id=None,
        query_id="src-1",
        status="queued",
        path="/s",
        seed=0,
        config={},
    )
    assert [r["kind"] for r in Catalog(path).list_runs()] == ["visual", "slam"]
