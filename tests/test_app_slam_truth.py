"""An Intel-style ``.npz`` SLAM upload with its truth CSV (a second multipart part, or a later
``PUT /api/sources/{id}/track``), against a real uvicorn server: the run's per-step error and
ATE use the truth, and equal those of ``run_slam`` on the npz with the CSV beside it; a
malformed CSV is a 422 naming the file and line, and nothing is kept."""

from __future__ import annotations

import functools
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from helpers import shot, wait_status
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.slam.logs import MATCHES_CSV
from vizloc.slam.motion import between
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.room import box_room, loop_poses, simulate
from vizloc.slam.run_slam import run_slam

SCANS = 60
PARTICLES = 10
TRUTH_EVERY = 3
_wait = functools.partial(wait_status, timeout_s=120)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(Settings(data_dir=tmp_path_factory.mktemp("truth-data"), viser=False)) as srv:
        yield srv


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A simulated loop in a box room as an Intel-style npz (odometry with drift) and a truth
    CSV of every third scan (the dataset's six columns)."""
    folder = tmp_path_factory.mktemp("intel-like")
    poses = loop_poses(SCANS)
    scans = simulate(poses, box_room(), n_beams=90)
    rng = np.random.default_rng(0)
    inc = np.array([between(poses[k], poses[k + 1]) for k in range(SCANS - 1)] + [np.zeros(3)])
    inc[:-1] += rng.normal(0, [0.02, 0.02, 0.02], (SCANS - 1, 3))  # drifting odometry
    npz = folder / "loop.npz"
    np.savez(
        npz,
        ranges=np.stack([s.ranges_m for s in scans]),
        valid=np.stack([s.valid for s in scans]).astype(np.uint8),
        odom_increment=inc,
        beam_angles=scans[0].angles_rad,
        max_range=np.float32(30.0),
    )
    rows = ["raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s"]
    truth_at = list(range(1, SCANS, TRUTH_EVERY))
    for j, k in enumerate(truth_at):
        x, y, th = poses[k]
        rows.append(f"{k},{j},{x:.6f},{y:.6f},{th:.6f},{0.1 * k:.3f}")
    csv = folder / "truth.csv"
    csv.write_text("\n".join(rows) + "\n")
    return {"npz": npz, "csv": csv, "truth_at": truth_at}


def _upload(
    api: httpx.Client, npz: Path, csv: bytes | None, csv_name: str = "truth.csv"
) -> httpx.Response:
    files: dict[str, Any] = {"file": (npz.name, npz.read_bytes(), "application/octet-stream")}
    if csv is not None:
        files["track"] = (csv_name, csv, "text/csv")
    return api.post("/api/sources", files=files)


def _run(api: httpx.Client, source_id: str) -> dict[str, Any]:
    body = {"kind": "slam", "source_id": source_id, "n_particles": PARTICLES, "seed": 0}
    r = api.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    return _wait(api, f"/api/runs/{r.json()['id']}", ("done",))


def _library_metrics(log: dict[str, Any], tmp: Path) -> dict[str, Any]:
    """``run_slam`` on the npz with the CSV beside it under the dataset's name."""
    tmp.mkdir()
    shutil.copyfile(log["npz"], tmp / "loop.npz")
    shutil.copyfile(log["csv"], tmp / MATCHES_CSV)
    return run_slam(tmp / "loop.npz", tmp / "run", SlamConfig(n_particles=PARTICLES), seed=0)


def test_an_npz_with_its_truth_csv_gives_per_step_errors_and_the_ate(
    api: httpx.Client, log: dict[str, Any], tmp_path: Path
) -> None:
    r = _upload(api, log["npz"], log["csv"].read_bytes())
    assert r.status_code == 201, r.text
    src = r.json()
    assert src["kind"] == "slam" and src["codec"] == "intel_raw" and src["has_track"]
    assert src["frames"] == SCANS
    run = _run(api, src["id"])
    m = run["metrics"]
    assert m["truth_scans"] == len(log["truth_at"])
    assert m["ate_rmse_m"] is not None and m["ate_rmse_dead_reckoning_m"] is not None
    assert m["ate_rmse_m"] < m["ate_rmse_dead_reckoning_m"]  # SLAM corrects the drift
    # the same numbers as the library on the same files
    lib = _library_metrics(log, tmp_path / "lib")
    assert lib["truth_scans"] == m["truth_scans"]
    assert m["ate_rmse_m"] == pytest.approx(lib["ate_rmse_m"], rel=1e-9)
    assert m["ate_rmse_dead_reckoning_m"] == pytest.approx(
        lib["ate_rmse_dead_reckoning_m"], rel=1e-9
    )
    # an error at exactly the scans with truth
    series = api.get(f"/api/runs/{run['id']}/series").json()
    with_error = [k for k, e in enumerate(series["error_m"]) if e is not None]
    assert with_error == log["truth_at"]
    step = api.get(f"/api/runs/{run['id']}/steps/{log['truth_at'][5]}?particles=false").json()
    assert step["truth_pose"] is not None and 0 <= step["error_m"] < 0.5
    assert api.get(f"/api/runs/{run['id']}/steps/0?particles=false").json()["error_m"] is None
    # without the CSV the same log has no truth: no error, no ATE
    bare = _upload(api, log["npz"], None)
    assert bare.status_code == 201 and not bare.json()["has_track"]
    assert _run(api, bare.json()["id"])["metrics"]["ate_rmse_m"] is None


def test_a_truth_csv_put_later_is_checked_then_used(
    api: httpx.Client, server: LiveServer, log: dict[str, Any]
) -> None:
    r = api.post("/api/sources?filename=loop.npz", content=log["npz"].read_bytes())
    assert r.status_code == 201 and not r.json()["has_track"]
    sid = r.json()["id"]
    folder = Path(server.settings.data_dir) / "sources" / sid
    before = sorted(p.name for p in folder.iterdir())
    bad = "raw_scan_index,x_m,y_m,theta_rad\n1,0,0,0\n4,0,zero,0\n"
    r = api.put(f"/api/sources/{sid}/track?filename=mine.csv", content=bad)
    assert r.status_code == 422 and r.json()["detail"].startswith("mine.csv:3: pose: 'zero'")
    assert sorted(p.name for p in folder.iterdir()) == before
    assert not api.get(f"/api/sources/{sid}").json()["has_track"]
    assert api.put(f"/api/sources/{sid}/track?filename=t.gpx", content=b"<gpx/>").status_code == 422
    # the minimal four columns are enough
    rows = [line.split(",") for line in log["csv"].read_text().splitlines()[1:]]
    good = "raw_scan_index,x_m,y_m,theta_rad\n" + "".join(
        f"{r[0]},{r[2]},{r[3]},{r[4]}\n" for r in rows
    )
    r = api.put(f"/api/sources/{sid}/track?filename=mine.csv", content=good)
    assert r.status_code == 200, r.text
    assert r.json()["has_track"] and (folder / MATCHES_CSV).is_file()
    m = _run(api, sid)["metrics"]
    assert m["truth_scans"] == len(log["truth_at"]) and m["ate_rmse_m"] is not None


HEADER = "raw_scan_index,x_m,y_m,theta_rad\n"


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (HEADER + "1,0,0,0\n2,0.5,y,0\n", "truth.csv:3: pose: 'y' is not a number"),
        ("scan,x,y\n1,0,0\n", "truth.csv:1: header must name raw_scan_index, x_m, y_m, theta_rad"),
        (HEADER + "1,0,0,0\n7,1,1\n", "truth.csv:3: expected 4 fields, got 3"),
        (HEADER + f"{SCANS},0,0,0\n", f"truth.csv:2: raw_scan_index {SCANS} outside 0…{SCANS - 1}"),
        (
            HEADER + "4,0,0,0\n5,0,0,0\n4,1,1,0\n",
            "truth.csv:4: raw_scan_index 4 appears twice (also line 2)",
        ),
        (HEADER + "1.5,0,0,0\n", "truth.csv:2: raw_scan_index '1.5' is not an integer"),
        (HEADER + "1,nan,0,0\n", "truth.csv:2: pose: non-finite value"),
        (HEADER, "truth.csv: the truth CSV holds no poses"),
        (HEADER.encode() + b"1,0,0,\xff\n", "truth.csv:2: not UTF-8 text"),
    ],
)
def test_a_malformed_truth_csv_is_422_naming_the_line_and_nothing_is_kept(
    api: httpx.Client, server: LiveServer, log: dict[str, Any], body: str | bytes, reason: str
) -> None:
    before = api.get("/api/sources").json()
    data = body.encode() if isinstance(body, str) else body
    r = _upload(api, log["npz"], data)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(reason), r.json()
    assert str(server.settings.data_dir) not in r.json()["detail"]
    assert api.get("/api/sources").json() == before
    assert list((Path(server.settings.data_dir) / "uploads").iterdir()) == []


def test_a_truth_csv_goes_only_with_an_npz(
    api: httpx.Client, log: dict[str, Any], tmp_path: Path
) -> None:
    r = _upload(api, log["npz"], b"<gpx/>", "truth.gpx")
    assert r.status_code == 422 and "takes no track file but a truth CSV" in r.json()["detail"]
    carmen = tmp_path / "room.log"
    carmen.write_text("FLASER 2 1.0 1.0 0 0 0 0 0 0 1.0 host 1.0\n")
    r = _upload(api, carmen, log["csv"].read_bytes())
    assert (
        r.status_code == 422 and "a SLAM log (room.log) takes no track file" in r.json()["detail"]
    )


def test_the_library_page_uploads_an_npz_with_its_truth_csv(
    server: LiveServer, api: httpx.Client, log: dict[str, Any], browser: Browser
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        page.goto(f"{server.url}/")
        page.set_input_files("#file-input", str(log["npz"]))
        page.set_input_files("#track-input", str(log["csv"]))
        page.click("#upload-btn")
        expect(page.locator("#upload-msg")).to_contain_text(f": {SCANS} scans", timeout=30_000)
        sid = page.locator("#upload-msg").inner_text().split()[1].rstrip(":")
        row = page.locator(f'#sources tr[data-id="{sid}"]')
        expect(row).to_contain_text("loop.npz", timeout=30_000)
        expect(row.locator("td").nth(5)).to_have_text("yes", timeout=30_000)
        shot(page, "library-npz-with-truth.png")
    finally:
        page.close()
    assert api.get(f"/api/sources/{sid}").json()["has_track"]
