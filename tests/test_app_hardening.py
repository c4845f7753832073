"""Issue #17 against a real uvicorn server: no 5xx, impossible parameters refused at request
time naming the field, bad media refused on arrival naming the uploaded file and the first bad
frame, the smaller cases (cancel of a finished run, names with spaces, a map interrupted
mid-build). README "Bad input, faults and load".
"""

from __future__ import annotations

import io
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import av
import cv2
import httpx
import numpy as np
import pytest
from helpers import poll, wait_status

from app.catalog import Catalog, ReferenceGone
from app.settings import Settings
from app.testing import LiveServer

FRAMES = 24  # frames of the small drive


def _png(seed: int, w: int = 64, h: int = 48) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _frames_zip(n: int = FRAMES) -> bytes:
    return _zip({f"f{i:03d}.png": _png(i) for i in range(n)})


def _h264(n: int = 200) -> bytes:
    """A 160×120 H.264 mp4 of ``n`` frames (PyAV's libx264), moving bars over noise."""
    buf = io.BytesIO()
    box = av.open(buf, "w", format="mp4")
    st = box.add_stream("libx264", rate=20)
    st.width, st.height, st.pix_fmt = 160, 120, "yuv420p"
    rng = np.random.default_rng(0)
    for i in range(n):
        img = rng.integers(0, 60, (120, 160, 3), dtype=np.uint8)
        img[:, (i * 3) % 140 : (i * 3) % 140 + 20] = 255
        for packet in st.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
            box.mux(packet)
    for packet in st.encode():
        box.mux(packet)
    box.close()
    return buf.getvalue()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("hardening-data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        yield srv


def _upload(api: httpx.Client, name: str = "walk.zip", body: bytes | None = None) -> dict:
    r = api.post("/api/sources", params={"filename": name}, content=body or _frames_zip())
    assert r.status_code == 201, r.text
    return dict(r.json())


@pytest.fixture(scope="module")
def built(api: httpx.Client) -> dict[str, Any]:
    """A source, its done map and a finished run on it."""
    src = _upload(api)
    r = api.post("/api/maps", json={"source_id": src["id"], "spacing_m": 1.0})
    assert r.status_code == 202, r.text
    mp = wait_status(api, f"/api/maps/{r.json()['id']}", "done")
    body = {"map_id": mp["id"], "query_id": src["id"], "n_particles": 50}
    run = api.post("/api/runs", json=body).json()
    done = wait_status(api, f"/api/runs/{run['id']}", "done")
    return {"source": src, "map": mp, "run": done}


def _snapshot(api: httpx.Client, server: LiveServer) -> tuple[Any, ...]:
    data = Path(server.settings.data_dir)
    return (
        api.get("/api/sources").json(),
        api.get("/api/maps").json(),
        [r["id"] for r in api.get("/api/runs").json()],
        sorted(p.name for p in (data / "sources").iterdir()),
        sorted(p.name for p in (data / "uploads").iterdir()),
    )


def _refused(api: httpx.Client, server: LiveServer, send: Any, status: int = 422) -> Any:
    """``send()`` is refused with ``status``, nothing is catalogued or queued; its detail."""
    before = _snapshot(api, server)
    r = send()
    assert r.status_code == status, r.text
    assert _snapshot(api, server) == before
    assert str(server.settings.data_dir) not in r.text
    return r.json()["detail"]


def _loc(detail: Any) -> list[str]:
    return [str(part) for part in detail[0]["loc"]]


# -- item 4: no 5xx ----------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [2**63, 2**64 + 5, 10**30])
def test_a_seed_beyond_64_bits_is_422_for_both_kinds(
    api: httpx.Client, server: LiveServer, built: dict[str, Any], seed: int
) -> None:
    visual = {"map_id": built["map"]["id"], "query_id": built["source"]["id"], "seed": seed}
    slam = {"kind": "slam", "source_id": built["source"]["id"], "seed": seed}
    for body in (visual, slam):
        detail = _refused(api, server, lambda b=body: api.post("/api/runs", json=b))
        assert _loc(detail)[-1] == "seed", detail


def test_the_largest_seed_runs(api: httpx.Client, built: dict[str, Any]) -> None:
    body = {"map_id": built["map"]["id"], "query_id": built["source"]["id"], "seed": 2**63 - 1}
    r = api.post("/api/runs", json={**body, "n_particles": 20})
    assert r.status_code == 202, r.text
    assert wait_status(api, f"/api/runs/{r.json()['id']}", "done")["seed"] == 2**63 - 1


def test_deleting_a_source_while_a_map_of_it_is_posted_is_never_a_5xx(
    api: httpx.Client, server: LiveServer
) -> None:
    """40 races of ``DELETE /api/sources/{id}`` against ``POST /api/maps`` on it (a barrier
    releases both at once); every pair ends consistently: 204 + 404/409, or 202 + 409."""
    outcomes: dict[tuple[int, int], int] = {}
    queued: list[str] = []  # the maps that won their race: built in the background
    for i in range(40):
        src = _upload(api, f"race{i}.zip", _frames_zip(4))
        barrier = threading.Barrier(2)
        got: dict[str, Any] = {}

        def delete(sid: str = src["id"], out: dict[str, Any] = got, barrier: Any = barrier) -> None:
            with httpx.Client(base_url=server.url, timeout=60) as c:
                barrier.wait()
                out["delete"] = c.delete(f"/api/sources/{sid}").status_code

        def build(sid: str = src["id"], out: dict[str, Any] = got, barrier: Any = barrier) -> None:
            with httpx.Client(base_url=server.url, timeout=60) as c:
                barrier.wait()
                r = c.post("/api/maps", json={"source_id": sid})
                out["map"] = r.status_code
                if r.status_code == 202:
                    out["map_id"] = r.json()["id"]

        threads = [threading.Thread(target=delete), threading.Thread(target=build)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        pair = (got["delete"], got["map"])
        outcomes[pair] = outcomes.get(pair, 0) + 1
        assert pair in ((204, 404), (204, 409), (409, 202)), (i, pair)
        gone = api.get(f"/api/sources/{src['id']}").status_code == 404
        assert gone == (pair[0] == 204), (i, pair)
        if "map_id" in got:
            queued.append(got["map_id"])
    print("race outcomes (delete, map):", outcomes)
    # the next tests compare the catalogue before and after a request: these builds must not
    # finish in the middle of one (a loaded machine finished one there)
    for map_id in queued:
        wait_status(api, f"/api/maps/{map_id}", "done")


def test_the_catalogue_refuses_a_map_of_a_deleted_source(tmp_path: Path) -> None:
    """Both orders of the race, one after the other (what the race test hits by chance)."""
    cat = Catalog(tmp_path / "catalog.sqlite")
    fields = dict(kind="images", frames=3, fps=1.0, width=4, height=4, duration_s=3.0)
    cat.add_source(
        id="src-a", name="a.zip", path="/x", track_path=None, codec="png", bytes=1, **fields
    )
    assert cat.delete_source("src-a") == []
    with pytest.raises(ReferenceGone, match="source_id src-a"):
        cat.add_map(
            id="map-a", source_id="src-a", status="queued", path="/m", frames_total=3, config={}
        )
    cat.add_source(
        id="src-b", name="b.zip", path="/x", track_path=None, codec="png", bytes=1, **fields
    )
    cat.add_map(
        id="map-b", source_id="src-b", status="queued", path="/m", frames_total=3, config={}
    )
    assert cat.delete_source("src-b") == ["map-b"]
    assert cat.get_source("src-b") is not None


# -- item 6: impossible parameters ------------------------------------------------------------
def test_impossible_run_ranges_are_422_naming_the_field(
    api: httpx.Client, server: LiveServer, built: dict[str, Any]
) -> None:
    base = {"map_id": built["map"]["id"], "query_id": built["source"]["id"]}
    cases: list[tuple[dict[str, Any], str]] = [
        ({"start": 15, "stop": 10}, "stop"),
        ({"start": 10, "stop": 10}, "stop"),
        ({"start": FRAMES}, "start"),
        ({"start": 5000}, "start"),
        ({"start": False}, "start"),
        ({"stop": True}, "stop"),
        ({"particles": True}, "particles"),
        ({"stride": 1.0}, "stride"),
        ({"seed": "3"}, "seed"),
        ({"start_paused": 1}, "start_paused"),
    ]
    for extra, field in cases:
        detail = _refused(api, server, lambda e=extra: api.post("/api/runs", json={**base, **e}))
        text = detail if isinstance(detail, str) else _loc(detail)[-1]
        assert text.startswith(field), (extra, detail)


def test_impossible_map_parameters_are_422_naming_the_field(
    api: httpx.Client, server: LiveServer, built: dict[str, Any]
) -> None:
    sid = built["source"]["id"]
    for extra, field in [
        ({"start": 5000}, "start"),
        ({"start": FRAMES}, "start"),
        ({"start": 8, "stop": 3}, "stop"),
        ({"start": False}, "start"),
        ({"keyframe_every": True}, "keyframe_every"),
        ({"use_track": 0}, "use_track"),
    ]:
        body = {"source_id": sid, "spacing_m": 1.0, **extra}
        detail = _refused(api, server, lambda b=body: api.post("/api/maps", json=b))
        text = detail if isinstance(detail, str) else _loc(detail)[-1]
        assert text.startswith(field), (extra, detail)


def test_a_scene_step_given_as_a_boolean_is_422(api: httpx.Client, built: dict[str, Any]) -> None:
    r = api.put(
        "/api/views/view-000000000000/run", json={"run_id": built["run"]["id"], "step": False}
    )
    assert r.status_code == 422 and _loc(r.json()["detail"])[-1] == "step"


# -- item 8: smaller ---------------------------------------------------------------------------
def test_cancel_of_a_run_that_is_not_active_is_409(
    api: httpx.Client, built: dict[str, Any]
) -> None:
    rid = built["run"]["id"]
    r = api.post(f"/api/runs/{rid}/cancel")
    assert r.status_code == 409 and "done: nothing to cancel" in r.json()["detail"]
    body = {"map_id": built["map"]["id"], "query_id": built["source"]["id"], "start_paused": True}
    live = api.post("/api/runs", json=body).json()
    wait_status(api, f"/api/runs/{live['id']}", "paused")
    assert api.post(f"/api/runs/{live['id']}/cancel").status_code == 200
    wait_status(api, f"/api/runs/{live['id']}", "interrupted")
    assert api.post(f"/api/runs/{live['id']}/cancel").status_code == 409


def test_cancel_of_a_map_that_is_not_queued_or_building_is_409(
    api: httpx.Client, server: LiveServer, built: dict[str, Any]
) -> None:
    done = built["map"]["id"]
    r = api.post(f"/api/maps/{done}/cancel")
    assert r.status_code == 409 and r.json()["detail"] == f"map {done} is done: nothing to cancel"
    # a build that waits for a slot (both held by runs that wait 10 s between steps) is queued:
    # cancelling it is 200, then it is interrupted, and a second cancel is 409
    body = {"map_id": done, "query_id": built["source"]["id"], "n_particles": 50, "delay_s": 10}
    holders = [api.post("/api/runs", json=body).json()["id"] for _ in range(2)]
    for rid in holders:
        poll(api, f"/api/runs/{rid}", lambda b: b["status"] == "running" and b["steps"] >= 1)
    queued = api.post("/api/maps", json={"source_id": built["source"]["id"]}).json()
    assert api.get(f"/api/maps/{queued['id']}").json()["status"] == "queued"
    assert api.post(f"/api/maps/{queued['id']}/cancel").status_code == 200
    end = wait_status(api, f"/api/maps/{queued['id']}", "interrupted")
    assert end["keyframes"] == 0
    r = api.post(f"/api/maps/{queued['id']}/cancel")
    assert r.status_code == 409 and "is interrupted: nothing to cancel" in r.json()["detail"]
    for rid in holders:
        assert api.post(f"/api/runs/{rid}/cancel").status_code == 200
        wait_status(api, f"/api/runs/{rid}", "interrupted")
    assert not (Path(server.settings.data_dir) / "maps" / queued["id"]).exists()


def test_a_file_name_is_stored_without_surrounding_spaces(api: httpx.Client) -> None:
    src = _upload(api, "  spaced walk.zip \t", _frames_zip(3))
    assert src["name"] == "spaced walk.zip"


def test_an_interrupted_map_reports_no_key_frames(api: httpx.Client, server: LiveServer) -> None:
    """The catalogue row of a build cut off by a crash still holds its progress (338 key
    frames selected so far) but no map folder: the API reports 0, and start-up recovery
    resets the row."""
    src = _upload(api, "cut.zip", _frames_zip(3))
    cat = Catalog(Path(server.settings.data_dir) / "catalog.sqlite")  # the server's own file
    for status in ("interrupted", "failed"):
        mid = f"map-cut-{status}"
        cat.add_map(
            id=mid, source_id=src["id"], status=status, path="/gone", frames_total=3, config={}
        )
        cat.update_map(mid, keyframes=338, error="/srv/data/sources/src-x/cut.zip: cut")
        got = api.get(f"/api/maps/{mid}").json()
        assert got["keyframes"] == 0 and got["error"] == "cut.zip: cut", got
        assert [m["keyframes"] for m in api.get("/api/maps").json() if m["id"] == mid] == [0]
    cat.add_map(
        id="map-cut-live",
        source_id=src["id"],
        status="building",
        path="/x",
        frames_total=3,
        config={},
    )
    cat.update_map("map-cut-live", keyframes=338)
    assert cat.mark_interrupted() == 1
    assert cat.get_map("map-cut-live")["keyframes"] == 0  # type: ignore[index]


# -- item 5: media checked on arrival ----------------------------------------------------------
def test_an_image_zip_with_an_undecodable_frame_is_refused_naming_it(
    api: httpx.Client, server: LiveServer
) -> None:
    members = {f"f{i:03d}.png": _png(i) for i in range(30)}
    members["f020.png"] = b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8  # garbage after the magic
    send = lambda: api.post(  # noqa: E731
        "/api/sources", params={"filename": "street.zip"}, content=_zip(members)
    )
    detail = _refused(api, server, send)
    assert detail.startswith("street.zip/00000020_f020.png: unreadable image"), detail


def test_a_video_with_garbage_mid_stream_is_refused_naming_the_frame(
    api: httpx.Client, server: LiveServer
) -> None:
    good = _h264()
    bad = bytearray(good)
    mid = len(bad) // 2
    bad[mid : mid + 40_000] = np.random.default_rng(1).integers(0, 256, 40_000, np.uint8).tobytes()
    send = lambda: api.post(  # noqa: E731
        "/api/sources", params={"filename": "drive.mp4"}, content=bytes(bad)
    )
    detail = _refused(api, server, send)
    assert detail.startswith("drive.mp4: decoding failed at frame "), detail
    assert "of 200" in detail
    ok = api.post("/api/sources", params={"filename": "drive.mp4"}, content=good)
    assert ok.status_code == 201 and ok.json()["frames"] == 200
