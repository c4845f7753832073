"""The dashboard on real Gardens Point frames: upload videos and a track, build, run, read back.

The videos are encoded from the dataset's day_left (map) and day_right (query) frames; the
track is the dataset's route positions (``gp_pos.csv``, normalised map coordinates) scaled to
metres with a frame column. Query frame i shows the place of map frame i (``truth=index``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.settings import Settings
from app.testing import LiveServer
from vizloc.io.datasets import datasets_root
from vizloc.io.videoio import encode_image_folder

ROUTE_SCALE_M = 500.0  # gp_pos.csv is normalised to the route map; an assumed size in metres


@pytest.fixture(scope="module")
def gp_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = datasets_root() / "gardens_point_walking"
    work = tmp_path_factory.mktemp("gp-app")
    out = {}
    for name in ("day_left", "day_right"):
        out[name] = work / f"{name}.mp4"
        encode_image_folder(root / name, out[name], fps=2.0)
    pos = np.loadtxt(root / "gp_pos.csv", delimiter=",")  # (200, 2)
    track = work / "gp_track.csv"
    rows = [f"{i},{x * ROUTE_SCALE_M:.3f},{-y * ROUTE_SCALE_M:.3f}" for i, (x, y) in enumerate(pos)]
    track.write_text("frame,x_m,y_m\n" + "\n".join(rows) + "\n", encoding="utf-8")
    out["track"] = track
    return out


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    data = tmp_path_factory.mktemp("gp-data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as client:
            yield client


def _until(api: httpx.Client, url: str, status: str) -> dict:
    deadline = time.monotonic() + 120
    while (body := api.get(url).json())["status"] != status:
        assert body["status"] != "failed" and time.monotonic() < deadline, body
        time.sleep(0.1)
    return body


def test_gardens_point_day_left_to_day_right_through_the_api(
    api: httpx.Client, gp_files: dict[str, Path]
) -> None:
    ids = {}
    for name in ("day_left", "day_right"):
        files = {
            "file": (f"{name}.mp4", gp_files[name].read_bytes(), "video/mp4"),
            "track": ("gp_track.csv", gp_files["track"].read_bytes(), "text/csv"),
        }
        r = api.post("/api/sources", files=files)
        assert r.status_code == 201, r.text
        src = r.json()
        assert (src["frames"], src["width"], src["height"], src["codec"]) == (200, 960, 540, "h264")
        ids[name] = src["id"]
    # a map geo-referenced by the uploaded track: key frames sit on the track's positions
    geo = api.post("/api/maps", json={"source_id": ids["day_left"], "keyframe_every": 10}).json()
    _until(api, f"/api/maps/{geo['id']}", "done")
    kf = api.get(f"/api/maps/{geo['id']}/keyframes").json()
    assert kf["frame_index"] == list(range(0, 200, 10))
    pos = np.loadtxt(gp_files["track"], delimiter=",", skiprows=1)
    np.testing.assert_allclose(kf["xy_m"], pos[::10, 1:], atol=1e-3)
    # the localization map as in the library's own Gardens Point test: a key frame per frame
    body = {"source_id": ids["day_left"], "use_track": False, "spacing_m": 1.0}
    m = api.post("/api/maps", json=body).json()
    built = _until(api, f"/api/maps/{m['id']}", "done")
    assert built["keyframes"] == 200
    run = api.post(
        "/api/runs", json={"map_id": m["id"], "query_id": ids["day_right"], "truth": "index"}
    ).json()
    done = _until(api, f"/api/runs/{run['id']}", "done")
    assert done["steps"] == 200
    metrics = done["metrics"]
    assert metrics["error_unit"] == "frames" and metrics["tolerance"] == 2.0
    assert metrics["converged_at_frame"] is not None and metrics["converged_at_frame"] <= 15
    assert metrics["fraction_within_tolerance_after_convergence"] >= 0.95
    for k in (0, 100, 199):
        s = api.get(f"/api/runs/{run['id']}/steps/{k}", params={"particles": False}).json()
        assert s["frame_index"] == k and s["truth_frame"] == k
        assert s["converged"] == (s["localization"] == "localized")
        if k >= 100:
            # a fix was made long before; a frame of weak evidence may say "lost" for a step
            assert abs(s["estimate_frame"] - k) <= 2.0 and s["localization"] != "searching"
    tum = api.get(f"/api/runs/{run['id']}/trajectory.tum").text.splitlines()
    rows = [r.split() for r in tum if r and not r.startswith("#")]
    assert len(rows) == 200 and all(len(r) == 8 for r in rows)
    assert [float(r[0]) for r in rows[:3]] == pytest.approx([0.0, 0.5, 1.0])
