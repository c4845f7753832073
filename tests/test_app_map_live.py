"""A map build shows its key frames while it runs (real uvicorn server, real video)."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from app.live_maps import KEEP_THUMBNAILS, LiveKeyframes
from app.settings import Settings
from app.testing import LiveServer
from vizloc.route.keyframes import BuildProgress, MapBuildConfig, build_map
from vizloc.synth.drive import SynthConfig, generate_drive


def test_live_keyframes_follow_the_builder_and_keep_only_recent_thumbnails(tmp_path: Path):
    generate_drive(tmp_path / "d", SynthConfig(duration_s=12, fps=8, width_px=160, height_px=120))
    live = LiveKeyframes()
    reports: list[BuildProgress] = []

    def progress(p: BuildProgress) -> None:
        reports.append(p)
        live.add(p)

    kmap = build_map(
        tmp_path / "d" / "map.mp4",
        tmp_path / "map",
        MapBuildConfig(keyframe_every=1),
        track=tmp_path / "d" / "map_track.csv",
        progress=progress,
    )
    snap = live.snapshot()
    assert snap["count"] == kmap.size > KEEP_THUMBNAILS
    np.testing.assert_allclose(snap["s_m"], kmap.s_m)
    np.testing.assert_allclose(snap["xy_m"], kmap.xy_m)
    assert snap["frame_index"] == kmap.frame_index.tolist()
    assert snap["thumbnails"] == list(range(kmap.size - KEEP_THUMBNAILS, kmap.size))
    last = live.thumbnail(kmap.size - 1)
    assert last is not None and last == kmap.thumbnail_path(kmap.size - 1).read_bytes()
    assert live.thumbnail(0) is None
    assert sum(p.keyframe_index is not None for p in reports) == kmap.size


def test_the_api_lists_key_frames_as_they_are_selected(tmp_path: Path):
    drive = tmp_path / "d"
    generate_drive(drive, SynthConfig(duration_s=30, fps=10, width_px=240, height_px=180))
    with (
        LiveServer(Settings(data_dir=tmp_path / "data", viser=False)) as srv,
        httpx.Client(base_url=srv.url, timeout=60) as api,
    ):
        files = {
            "file": ("map.mp4", (drive / "map.mp4").read_bytes(), "video/mp4"),
            "track": ("map_track.csv", (drive / "map_track.csv").read_bytes(), "text/csv"),
        }
        src = api.post("/api/sources", files=files).json()
        body = {"source_id": src["id"], "keyframe_every": 1}
        map_id = api.post("/api/maps", json=body).json()["id"]
        partial: list[dict] = []
        deadline = time.monotonic() + 120
        while api.get(f"/api/maps/{map_id}").json()["status"] in ("queued", "building"):
            kf = api.get(f"/api/maps/{map_id}/keyframes")
            if kf.status_code == 200 and not kf.json()["complete"] and kf.json()["count"]:
                partial.append(kf.json())
                newest = kf.json()["thumbnails"][-1]
                jpg = api.get(f"/api/maps/{map_id}/keyframes/{newest}.jpg")
                if jpg.status_code == 200:  # (the build may end between the two requests)
                    img = cv2.imdecode(np.frombuffer(jpg.content, np.uint8), cv2.IMREAD_COLOR)
                    assert img is not None and img.shape[0] > 0
                    partial[-1]["jpeg_ok"] = True
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert api.get(f"/api/maps/{map_id}").json()["status"] == "done"
        final = api.get(f"/api/maps/{map_id}/keyframes").json()
        assert final["complete"] and final["count"] > KEEP_THUMBNAILS
        assert len(partial) >= 2, "no poll saw the build in progress"
        print(f"{len(partial)} polls during the build")
        assert any(p.get("jpeg_ok") for p in partial)
        counts = [p["count"] for p in partial]
        assert counts == sorted(counts) and counts[0] < final["count"]
        for p in partial:  # what was shown live is what the map holds
            n = p["count"]
            np.testing.assert_allclose(p["s_m"], final["s_m"][:n])
            assert len(p["thumbnails"]) <= KEEP_THUMBNAILS
        old = api.get(f"/api/maps/{map_id}/keyframes/0.jpg")
        assert old.status_code == 200  # once built, every thumbnail is served from disk
