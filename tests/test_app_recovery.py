"""Start-up recovery of a data folder, and damaged run folders reported instead of served."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import httpx
import pytest
from helpers import make_map, poll, upload

from app.catalog import Catalog
from app.recovery import recover
from app.settings import Settings
from app.testing import LiveServer
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import STATE_TYPES
from vizloc.run.checkpoint import load_checkpoint
from vizloc.run.store import DATA_NAME, INDEX_NAME, META_NAME
from vizloc.synth.drive import SynthConfig, generate_drive


def _source_row(cat: Catalog, sid: str, path: Path) -> None:
    cat.add_source(
        id=sid,
        name=path.name,
        kind="video",
        path=str(path),
        track_path=None,
        frames=10,
        fps=10.0,
        width=64,
        height=48,
        duration_s=1.0,
        codec="h264",
        bytes=1,
    )


def _map_row(cat: Catalog, mid: str, sid: str, status: str, data: Path) -> None:
    cat.add_map(id=mid, source_id=sid, status=status, path=str(data / "maps" / mid), config={})


def test_recovery_removes_leftovers_and_settles_maps_left_building(
    tmp_path: Path, route_folders: tuple[Path, Path]
) -> None:
    data = tmp_path / "data"
    for sub in ("uploads", "sources", "maps", "runs"):
        (data / sub).mkdir(parents=True)
    cat = Catalog(data / "catalog.sqlite")
    # a source with its file, one whose file is gone, and a folder nobody catalogued
    (data / "sources" / "src-ok").mkdir()
    (data / "sources" / "src-ok" / "a.mp4").write_bytes(b"x")
    (data / "sources" / "src-ok" / ".track-upload.csv").write_text("t_s,x_m\n0,")
    _source_row(cat, "src-ok", data / "sources" / "src-ok" / "a.mp4")
    _source_row(cat, "src-gone", data / "sources" / "src-gone" / "b.mp4")
    (data / "sources" / "src-orphan").mkdir()
    (data / "sources" / "src-orphan" / "c.mp4").write_bytes(b"x")
    # a partial upload and the temp folder of a build that died
    (data / "uploads" / "up-1").mkdir()
    (data / "uploads" / "up-1" / "big.mp4").write_bytes(b"\0" * 1000)
    (data / "maps" / ".map-dead.building-123").mkdir()
    # maps: renamed into place before the crash (complete), half there, done but deleted
    build_map(route_folders[0], data / "maps" / "map-complete", MapBuildConfig(spacing_m=1.0))
    _map_row(cat, "map-complete", "src-ok", "building", data)
    (data / "maps" / "map-half").mkdir()
    (data / "maps" / "map-half" / "keyframes.npz").write_bytes(b"junk")
    _map_row(cat, "map-half", "src-ok", "building", data)
    _map_row(cat, "map-lost", "src-ok", "done", data)

    rec = recover(data, cat)

    assert sorted(rec.removed) == [
        "maps/.map-dead.building-123",
        "maps/map-half",
        "sources/src-ok/.track-upload.csv",
        "sources/src-orphan",
        "uploads/up-1",
    ]
    assert rec.dropped_sources == ["src-gone"]
    assert [r["id"] for r in cat.list_sources()] == ["src-ok"]
    got = {m["id"]: (m["status"], m["keyframes"]) for m in cat.list_maps()}
    assert got == {
        "map-complete": ("done", 120),
        "map-half": ("interrupted", 0),
        "map-lost": ("failed", 0),
    }
    assert sorted(p.name for p in (data / "maps").iterdir()) == ["map-complete"]
    again = recover(data, cat)  # a second start finds nothing to do
    assert again.removed == [] and again.maps == {} and again.dropped_sources == []


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive")
    generate_drive(out, SynthConfig(duration_s=4, fps=8, width_px=128, height_px=96))
    return out


_poll = functools.partial(poll, timeout_s=90)


def _garble(path: Path, offset: int, n: int = 64) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(os.urandom(n))


def test_a_damaged_run_folder_is_reported_corrupt_not_served(tmp_path: Path, drive: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser=False)
    runs: list[str] = []
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        src = upload(api, drive / "map.mp4", drive / "map_track.csv")
        m = make_map(api, src["id"])
        body = {"map_id": m["id"], "query_id": src["id"], "n_particles": 100, "truth": "index"}
        for seed in range(5):
            runs.append(api.post("/api/runs", json={**body, "seed": seed}).json()["id"])
        for rid in runs:
            _poll(api, f"/api/runs/{rid}", lambda b: b["status"] == "done")
        n = api.get(f"/api/runs/{runs[0]}").json()["steps"]
        assert n > 10
    store = {rid: tmp_path / "data" / "runs" / rid / "store" for rid in runs}
    cut_index, garbage_middle, garbage_tail, bad_meta, intact = runs
    # an index cut short at an entry boundary: fewer steps, no torn tail
    idx = store[cut_index] / INDEX_NAME
    os.truncate(idx, idx.stat().st_size - 5 * 24)
    # garbage in the middle of the data; garbage over the last record; unreadable metadata
    _garble(
        store[garbage_middle] / DATA_NAME, (store[garbage_middle] / DATA_NAME).stat().st_size // 2
    )
    _garble(store[garbage_tail] / DATA_NAME, (store[garbage_tail] / DATA_NAME).stat().st_size - 100)
    (store[bad_meta] / META_NAME).write_text("{not json")

    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        status = {rid: api.get(f"/api/runs/{rid}").json() for rid in runs}
        assert status[cut_index]["status"] == "corrupt"
        assert f"{n - 5} readable steps" in status[cut_index]["error"]
        assert status[garbage_tail]["status"] == "corrupt"
        assert status[bad_meta]["status"] == "corrupt"
        assert "meta.json" in status[bad_meta]["error"]
        # the startup check reads the first and last records; the middle is caught on read
        assert status[garbage_middle]["status"] == "done"
        assert status[intact]["status"] == "done"
        for rid in (cut_index, garbage_tail, bad_meta):
            for url in ("/steps/0", "/series", "/steps/0/particles.bin"):
                res = api.get(f"/api/runs/{rid}{url}")
                assert res.status_code == 409, (rid, url, res.text)
                assert "damaged" in res.json()["detail"]
            assert api.post(f"/api/runs/{rid}/resume").status_code == 409
        bad = [
            k
            for k in range(n)
            if api.get(f"/api/runs/{garbage_middle}/steps/{k}").status_code != 200
        ]
        assert bad, "the garbage in the middle went unnoticed"
        res = api.get(f"/api/runs/{garbage_middle}/steps/{bad[0]}")
        assert res.status_code == 409 and "checksum mismatch" in res.json()["detail"]
        after = api.get(f"/api/runs/{garbage_middle}").json()
        assert after["status"] == "corrupt" and "checksum" in after["error"]
        assert api.get(f"/api/runs/{garbage_middle}/steps/0").status_code == 409
        # the intact run is served as before
        assert api.get(f"/api/runs/{intact}/steps/{n - 1}").json()["step"] == n - 1
        assert api.get(f"/api/runs/{intact}/series").json()["steps"] == n
        listed = {r["id"]: r["status"] for r in api.get("/api/runs").json()}
        assert listed[intact] == "done" and listed[cut_index] == "corrupt"


def test_a_cancelled_run_checkpoints_where_it_stopped_and_resumes_exactly(
    tmp_path: Path, drive: Path
) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser=False)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        src = upload(api, drive / "map.mp4", drive / "map_track.csv")
        m = make_map(api, src["id"])
        body = {"map_id": m["id"], "query_id": src["id"], "n_particles": 200, "seed": 9}
        run = api.post("/api/runs", json={**body, "delay_s": 0.05}).json()
        url = f"/api/runs/{run['id']}"
        _poll(api, url, lambda b: b["steps"] >= 5)
        api.post(f"{url}/cancel")
        stopped = _poll(api, url, lambda b: b["status"] == "interrupted")
        store_dir = tmp_path / "data" / "runs" / run["id"] / "store"
        ckpt = load_checkpoint(store_dir, STATE_TYPES)
        assert ckpt is not None and ckpt.steps == stopped["steps"] < stopped["total"]
        assert (tmp_path / "data" / "runs" / run["id"] / "metrics.json").is_file()
        assert api.post(f"{url}/resume").status_code == 200
        done = _poll(api, url, lambda b: b["status"] in ("done", "failed", "interrupted"))
        assert done["status"] == "done" and done["steps"] == done["total"]
        ref = api.post("/api/runs", json=body).json()
        _poll(api, f"/api/runs/{ref['id']}", lambda b: b["status"] == "done")
        for k in (0, stopped["steps"] - 1, stopped["steps"], done["total"] - 1):
            a = api.get(f"{url}/steps/{k}").json()
            b = api.get(f"/api/runs/{ref['id']}/steps/{k}").json()
            assert a == b, k
    ref_dir = tmp_path / "data" / "runs" / ref["id"] / "store"
    assert (store_dir / DATA_NAME).read_bytes() == (ref_dir / DATA_NAME).read_bytes()
