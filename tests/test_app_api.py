"""The dashboard API against a real uvicorn server on a loopback port (httpx, no mocks)."""

from __future__ import annotations

import functools
import json
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from helpers import wait_status
from websockets.sync.client import connect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.route.engine import LocalizeConfig, localize, make_context
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import load_map
from vizloc.route.truth import make_truth
from vizloc.synth.drive import SynthConfig, generate_drive

PARTICLES = 400


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("drive")
    manifest = generate_drive(
        out, SynthConfig(duration_s=8, fps=8, width_px=160, height_px=120, render_scale=0.5)
    )
    return {"dir": out, **manifest}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        yield srv


_wait = functools.partial(wait_status, timeout_s=60)


def _upload(api: httpx.Client, video: Path, track: Path | None) -> httpx.Response:
    files: dict[str, Any] = {"file": (video.name, video.read_bytes(), "video/mp4")}
    if track is not None:
        files["track"] = (track.name, track.read_bytes(), "text/csv")
    return api.post("/api/sources", files=files)


@pytest.fixture(scope="module")
def sources(api: httpx.Client, drive: dict[str, Any]) -> dict[str, dict]:
    d: Path = drive["dir"]
    m = _upload(api, d / "map.mp4", d / "map_track.csv")
    assert m.status_code == 201, m.text
    q = api.post(
        "/api/sources", params={"filename": "query.mp4"}, content=(d / "query.mp4").read_bytes()
    )
    assert q.status_code == 201, q.text
    t = api.put(
        f"/api/sources/{q.json()['id']}/track",
        params={"filename": "query_track.csv"},
        content=(d / "query_track.csv").read_bytes(),
    )
    assert t.status_code == 200, t.text
    return {"map": m.json(), "query": t.json()}


@pytest.fixture(scope="module")
def built_map(api: httpx.Client, sources: dict[str, dict]) -> dict:
    r = api.post("/api/maps", json={"source_id": sources["map"]["id"], "keyframe_spacing_m": 2.0})
    assert r.status_code == 202, r.text
    return _wait(api, f"/api/maps/{r.json()['id']}", ("done", "failed"))


def _start_run(api: httpx.Client, built_map: dict, sources: dict, **extra: Any) -> dict:
    body = {
        "map_id": built_map["id"],
        "query_id": sources["query"]["id"],
        "truth": "track",
        "n_particles": PARTICLES,
        "seed": 7,
        **extra,
    }
    r = api.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    return r.json()


@pytest.fixture(scope="module")
def done_run(api: httpx.Client, built_map: dict, sources: dict) -> dict:
    run = _start_run(api, built_map, sources)
    return _wait(api, f"/api/runs/{run['id']}", ("done", "failed"))


def test_uploads_are_probed_and_catalogued(
    api: httpx.Client, sources: dict[str, dict], drive: dict[str, Any]
) -> None:
    m, q = sources["map"], sources["query"]
    assert (m["kind"], m["frames"], m["width"], m["height"]) == (
        "video",
        drive["map"]["frames"],
        160,
        120,
    )
    assert m["codec"] == "h264" and m["fps"] == pytest.approx(8.0)
    assert q["frames"] == drive["query"]["frames"] and q["has_track"] and m["has_track"]
    assert q["bytes"] == (drive["dir"] / "query.mp4").stat().st_size
    listed = {s["id"] for s in api.get("/api/sources").json()}
    assert {m["id"], q["id"]} <= listed
    assert api.get(f"/api/sources/{m['id']}").json() == m
    jpg = api.get(f"/api/sources/{m['id']}/frames/3.jpg", params={"width": 80})
    assert jpg.status_code == 200 and jpg.content[:2] == b"\xff\xd8"


def _catalogue_snapshot(api: httpx.Client, server: LiveServer) -> tuple[list, list[str], list[str]]:
    data = Path(server.settings.data_dir)
    return (
        api.get("/api/sources").json(),
        sorted(p.name for p in (data / "sources").iterdir()),
        sorted(p.name for p in (data / "uploads").iterdir()),
    )


def test_corrupt_video_is_refused_with_a_reason_and_leaves_nothing(
    api: httpx.Client, server: LiveServer, sources: dict
) -> None:
    before = _catalogue_snapshot(api, server)
    junk = b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 40
    raw = api.post("/api/sources", params={"filename": "broken.mp4"}, content=junk)
    assert raw.status_code == 422
    assert raw.json()["detail"].startswith("broken.mp4: ")
    assert str(server.settings.data_dir) not in raw.json()["detail"]
    multi = api.post(
        "/api/sources", files={"file": ("noise.avi", b"not a video at all", "video/x-msvideo")}
    )
    assert multi.status_code == 422 and "noise.avi" in multi.json()["detail"]
    assert _catalogue_snapshot(api, server) == before
    assert before[2] == []


def test_malformed_track_is_refused_and_leaves_the_catalogue_unchanged(
    api: httpx.Client, server: LiveServer, drive: dict, sources: dict
) -> None:
    before = _catalogue_snapshot(api, server)
    d: Path = drive["dir"]
    bad = d / "bad_track.csv"
    bad.write_text("t_s,lat,lon\n0.0,abc,8.5\n1.0,47.1\n", encoding="utf-8")
    r = _upload(api, d / "map.mp4", bad)
    assert r.status_code == 422
    assert r.json()["detail"] == "bad_track.csv:2: column 'lat': 'abc' is not a number"
    put = api.put(
        f"/api/sources/{sources['map']['id']}/track",
        params={"filename": "t.csv"},
        content=bad.read_bytes(),
    )
    assert put.status_code == 422
    assert put.json()["detail"] == "t.csv:2: column 'lat': 'abc' is not a number"
    assert _catalogue_snapshot(api, server) == before
    assert api.get(f"/api/sources/{sources['map']['id']}").json()["has_track"]


def test_unknown_ids_are_404_and_bad_parameters_422(
    api: httpx.Client, built_map: dict, sources: dict, done_run: dict
) -> None:
    for url in (
        "/api/sources/src-nope",
        "/api/maps/map-nope",
        "/api/runs/run-nope",
        "/api/runs/run-nope/steps/0",
        "/api/runs/run-nope/trajectory.tum",
        f"/api/runs/{done_run['id']}/steps/{done_run['steps']}",
        f"/api/maps/{built_map['id']}/keyframes/9999.jpg",
    ):
        assert api.get(url).status_code == 404, url
    assert api.delete("/api/sources/src-nope").status_code == 404
    assert api.post("/api/runs/run-nope/pause").status_code == 404
    base = {"map_id": built_map["id"], "query_id": sources["query"]["id"]}
    assert api.post("/api/runs", json={**base, "map_id": "map-nope"}).status_code == 404
    assert api.post("/api/runs", json={**base, "n_particles": 1}).status_code == 422
    r = api.post("/api/runs", json={**base, "scorer": "no-such-scorer"})
    assert r.status_code == 422 and "scorer" in r.json()["detail"]
    assert (
        api.post(
            "/api/maps", json={"source_id": sources["map"]["id"], "keyframe_spacing_m": -1}
        ).status_code
        == 422
    )
    assert api.get("/api/sources", params={}).status_code == 200
    assert api.post("/api/sources").status_code == 422  # raw body without a filename
    # a source in use cannot be deleted
    assert api.delete(f"/api/sources/{sources['map']['id']}").status_code == 409
    assert api.post(f"/api/runs/{done_run['id']}/step").status_code == 409


def test_openapi_documents_every_route_with_its_errors(api: httpx.Client) -> None:
    spec = api.get("/openapi.json").json()
    paths = spec["paths"]
    for path, method in (
        ("/api/sources", "post"),
        ("/api/sources/{source_id}", "delete"),
        ("/api/maps", "post"),
        ("/api/runs/{run_id}/step", "post"),
        ("/api/runs/{run_id}/steps/{k}", "get"),
        ("/api/runs/{run_id}/trajectory.tum", "get"),
    ):
        assert method in paths[path], (path, method)
    assert "404" in paths["/api/runs/{run_id}/steps/{k}"]["get"]["responses"]
    assert "409" in paths["/api/runs/{run_id}/step"]["post"]["responses"]
    assert "422" in paths["/api/sources"]["post"]["responses"]


def test_map_build_reports_its_key_frames(api: httpx.Client, built_map: dict, drive: dict) -> None:
    assert built_map["status"] == "done", built_map
    assert built_map["frames_read"] == built_map["frames_total"] == drive["map"]["frames"]
    kf = api.get(f"/api/maps/{built_map['id']}/keyframes").json()
    assert kf["count"] == built_map["keyframes"] >= 10
    assert np.all(np.diff(kf["s_m"]) >= 2.0 - 1e-9)
    assert len(kf["xy_m"]) == kf["count"] and len(kf["xy_m"][0]) == 2
    thumb = api.get(f"/api/maps/{built_map['id']}/keyframes/0.jpg")
    assert thumb.status_code == 200 and thumb.content[:2] == b"\xff\xd8"


def test_finished_run_steps_equal_the_batch_engine(
    api: httpx.Client, server: LiveServer, done_run: dict, built_map: dict, drive: dict
) -> None:
    assert done_run["status"] == "done", done_run
    n = drive["query"]["frames"]
    assert done_run["steps"] == done_run["total"] == n and done_run["progress"] == 1.0
    assert done_run["metrics"]["frames"] == n
    # the same seed through vizloc.route.engine.localize gives the very same steps
    kmap = load_map(Path(server.settings.data_dir) / "maps" / built_map["id"])
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=PARTICLES))
    ctx = make_context(kmap, cfg, make_truth(kmap, drive["dir"] / "query_track.csv", None))
    batch = list(localize(ctx, drive["dir"] / "query.mp4", seed=7))
    for k in (0, n // 2, n - 1):
        s = api.get(f"/api/runs/{done_run['id']}/steps/{k}").json()
        ref = batch[k]
        assert s["step"] == k and s["frame_index"] == ref.frame_index
        assert s["estimate_s_m"] == pytest.approx(ref.estimate_s_m, abs=1e-9)
        assert s["ess"] == pytest.approx(ref.ess, abs=1e-9)
        assert s["error"] == pytest.approx(ref.error, abs=1e-9) and s["error_unit"] == "m"
        assert s["n_particles"] == PARTICLES == len(s["particles"]["s_m"])
        np.testing.assert_allclose(s["particles"]["log_w"], ref.log_weights, rtol=0, atol=1e-6)
        assert [t["keyframe"] for t in s["top"]] == ref.top_idx.tolist()
        scores = [t["score"] for t in s["top"]]
        assert scores == sorted(scores, reverse=True)
    last = api.get(f"/api/runs/{done_run['id']}/steps/{n - 1}", params={"particles": False}).json()
    assert last["particles"] is None
    assert last["converged"] == batch[-1].converged == (last["localization"] == "localized")
    assert last["error"] < 5.0
    # the run tracks the drive at its end (a single step may be `lost` on this 8 s drive)
    assert sum(s.localization == "localized" for s in batch[-10:]) >= 5


def test_step_media_scores_and_binary_particles(
    api: httpx.Client, done_run: dict, built_map: dict
) -> None:
    rid, k = done_run["id"], 5
    frame = api.get(f"/api/runs/{rid}/steps/{k}/frame.jpg")
    assert frame.status_code == 200 and frame.content[:2] == b"\xff\xd8"
    plain = cv2.imdecode(np.frombuffer(frame.content, np.uint8), cv2.IMREAD_COLOR)
    assert plain is not None and plain.shape == (120, 160, 3)
    over = api.get(f"/api/runs/{rid}/steps/{k}/frame.jpg", params={"edges": True}).content
    edged = cv2.imdecode(np.frombuffer(over, np.uint8), cv2.IMREAD_COLOR)
    assert edged is not None
    cyan = (edged[..., 0] > 200) & (edged[..., 1] > 200) & (edged[..., 2] < 90)
    assert cyan.sum() > 100  # the edge overlay is painted
    sc = api.get(f"/api/runs/{rid}/steps/{k}/scores").json()
    assert sc["n_keyframes"] == built_map["keyframes"] == len(sc["keyframe_s_m"])
    assert len(sc["scored_idx"]) == len(sc["scores"]) > 0
    js = api.get(f"/api/runs/{rid}/steps/{k}").json()
    binr = api.get(f"/api/runs/{rid}/steps/{k}/particles.bin")
    table = np.frombuffer(binr.content, dtype="<f4").reshape(-1, 3)
    assert int(binr.headers["x-particles"]) == PARTICLES == len(table)
    np.testing.assert_array_equal(table[:, 0], np.float32(js["particles"]["s_m"]))
    np.testing.assert_array_equal(table[:, 2], np.float32(js["particles"]["log_w"]))
    series = api.get(f"/api/runs/{rid}/series").json()
    assert series["steps"] == done_run["steps"] == len(series["ess"])
    assert series["error"][k] == pytest.approx(js["error"])


def test_tum_and_csv_exports_have_one_row_per_step(api: httpx.Client, done_run: dict) -> None:
    rid = done_run["id"]
    tum = api.get(f"/api/runs/{rid}/trajectory.tum")
    assert tum.status_code == 200
    rows = [line.split() for line in tum.text.splitlines() if line and not line.startswith("#")]
    assert len(rows) == done_run["steps"]
    assert all(len(r) == 8 for r in rows)
    for k in (0, len(rows) - 1):
        s = api.get(f"/api/runs/{rid}/steps/{k}", params={"particles": False}).json()
        assert float(rows[k][0]) == pytest.approx(s["t_s"], abs=1e-6)
        assert float(rows[k][1]) == pytest.approx(s["estimate_xy_m"][0], abs=1e-4)
        assert float(rows[k][2]) == pytest.approx(s["estimate_xy_m"][1], abs=1e-4)
    csv = api.get(f"/api/runs/{rid}/trajectory.csv").text.splitlines()
    assert len(csv) == done_run["steps"] + 1 and csv[0].startswith("t_s,")
    metrics = json.loads(api.get(f"/api/runs/{rid}/metrics.json").text)
    assert metrics["frames"] == done_run["steps"] and metrics["error_unit"] == "m"


def test_the_report_is_rendered_on_first_request_then_kept(
    api: httpx.Client, server: LiveServer, done_run: dict, built_map: dict, sources: dict
) -> None:
    # the job writes trajectory and metrics; the report's figures wait until someone asks
    folder = server.settings.data_dir / "runs" / done_run["id"]
    assert (folder / "metrics.json").is_file() and not (folder / "report.html").exists()
    first = api.get(f"/api/runs/{done_run['id']}/report.html")
    assert first.status_code == 200 and first.headers["content-type"].startswith("text/html")
    assert first.text.startswith("<!doctype html>") and "<img" in first.text
    kept = (folder / "report.html").stat().st_mtime_ns
    assert api.get(f"/api/runs/{done_run['id']}/report.html").text == first.text
    assert (folder / "report.html").stat().st_mtime_ns == kept  # served, not rendered again
    live = _start_run(api, built_map, sources, start_paused=True)
    assert api.get(f"/api/runs/{live['id']}/report.html").status_code == 409  # not ended yet
    api.post(f"/api/runs/{live['id']}/cancel")


def test_a_paused_run_advances_exactly_one_step_per_step_request(
    api: httpx.Client, built_map: dict, sources: dict
) -> None:
    run = _start_run(api, built_map, sources, delay_s=0.05)
    url = f"/api/runs/{run['id']}"
    time.sleep(0.3)
    paused = api.post(f"{url}/pause").json()
    assert paused["status"] == "paused"
    n = paused["steps"]
    assert 0 < n < paused["total"]
    time.sleep(0.3)
    assert api.get(url).json()["steps"] == n  # parked: no step happens on its own
    for i in range(1, 4):
        stepped = api.post(f"{url}/step").json()
        assert (stepped["steps"], stepped["status"]) == (n + i, "paused")
        assert api.get(url).json()["steps"] == n + i
        assert api.get(f"{url}/steps/{n + i - 1}").status_code == 200
        assert api.get(f"{url}/steps/{n + i}").status_code == 404
    assert api.post(f"{url}/resume").json()["status"] == "running"
    done = _wait(api, url, ("done", "failed"))
    assert done["status"] == "done" and done["steps"] == done["total"]


def test_a_run_started_paused_waits_at_step_zero(
    api: httpx.Client, built_map: dict, sources: dict
) -> None:
    run = _start_run(api, built_map, sources, start_paused=True)
    url = f"/api/runs/{run['id']}"
    body = _wait(api, url, ("paused",))
    assert body["steps"] == 0
    assert api.post(f"{url}/step").json()["steps"] == 1
    step0 = api.get(f"{url}/steps/0").json()
    assert step0["step"] == 0 and step0["frame_index"] == 0
    cancelled = api.post(f"{url}/cancel")
    assert cancelled.status_code == 200
    end = _wait(api, url, ("interrupted",))
    assert end["steps"] == 1 and end["error"] == "cancelled"
    tum = api.get(f"{url}/trajectory.tum").text.splitlines()
    assert len([r for r in tum if r and not r.startswith("#")]) == 1


def test_the_particle_count_s_former_name_is_still_taken(
    api: httpx.Client, built_map: dict, sources: dict
) -> None:
    body = {"map_id": built_map["id"], "query_id": sources["query"]["id"], "start_paused": True}
    run = api.post("/api/runs", json={**body, "particles": 37}).json()
    url = f"/api/runs/{run['id']}"
    _wait(api, url, ("paused",))
    assert api.get(url).json()["config"]["n_particles"] == 37
    assert api.post(f"{url}/step").json()["steps"] == 1
    assert api.get(f"{url}/steps/0").json()["n_particles"] == 37
    assert api.post(f"{url}/cancel").status_code == 200
    _wait(api, url, ("interrupted",))


def test_live_socket_delivers_every_step_in_order(
    server: LiveServer, api: httpx.Client, built_map: dict, sources: dict
) -> None:
    run = _start_run(api, built_map, sources, delay_s=0.01)
    ws_url = server.url.replace("http", "ws") + f"/api/runs/{run['id']}/live"
    steps: list[int] = []
    statuses: list[str] = []
    with connect(ws_url, open_timeout=10) as ws:
        for raw in ws:
            msg = json.loads(raw)
            if msg["type"] == "step":
                steps.append(msg["step"])
                assert msg["spread_m"] >= 0 and msg["ess"] > 0
            else:
                statuses.append(msg["status"])
    assert steps == list(range(run["total"]))
    assert statuses[-1] == "done"


def test_zip_of_images_becomes_an_image_folder_source(
    api: httpx.Client, server: LiveServer, tmp_path: Path
) -> None:
    rng = np.random.default_rng(3)
    archive = tmp_path / "walk.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for i in (1, 2, 10):  # natural order: img1, img2, img10
            ok, png = cv2.imencode(".png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
            assert ok
            zf.writestr(f"../../etc/img{i}.png", png.tobytes())  # no path reaches the disk
        zf.writestr("notes.txt", "ignored")
    r = api.post("/api/sources", params={"filename": "walk.zip"}, content=archive.read_bytes())
    assert r.status_code == 201, r.text
    src = r.json()
    assert (src["kind"], src["frames"], src["width"], src["height"]) == ("images", 3, 64, 48)
    folder = Path(server.settings.data_dir) / "sources" / src["id"] / "images"
    assert sorted(p.name for p in folder.iterdir()) == [
        "00000000_img1.png",
        "00000001_img2.png",
        "00000002_img10.png",
    ]
    assert api.delete(f"/api/sources/{src['id']}").status_code == 204
    assert api.get(f"/api/sources/{src['id']}").status_code == 404
    assert not folder.parent.exists()
    bad = api.post("/api/sources", params={"filename": "bad.zip"}, content=b"PK\x03\x04 broken")
    assert bad.status_code == 422 and bad.json()["detail"].startswith("bad.zip: not a zip file")


def test_an_upload_over_the_size_limit_is_413_and_leaves_nothing(tmp_path: Path) -> None:
    with (
        LiveServer(Settings(data_dir=tmp_path, viser=False, max_upload_mb=1)) as srv,
        httpx.Client(base_url=srv.url) as client,
    ):
        r = client.post("/api/sources", params={"filename": "big.mp4"}, content=b"\0" * (3 << 20))
        assert r.status_code == 413 and "1 MB" in r.json()["detail"]
        assert list((tmp_path / "uploads").iterdir()) == []
        assert client.get("/api/sources").json() == []
