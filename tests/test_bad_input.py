"""Hostile input against a real uvicorn server and the CLI: every refusal is precise and leaves
nothing behind (README "Bad input, faults and load"). Complements tests/test_app_api.py (corrupt
video, malformed track, unknown ids, raw-body 413) and tests/test_sources.py (codec edge cases).
"""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from helpers import png_header_only, zipped

from app.limits import FREE_SPACE_RESERVE
from app.settings import Settings
from app.testing import LiveServer
from vizloc.errors import InputError
from vizloc.io.trackio import MAX_TRACK_BYTES, read_track

LIMIT_MB = 4


def png(h: int = 48, w: int = 64, seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("data")
    with LiveServer(Settings(data_dir=data, viser=False, max_upload_mb=LIMIT_MB)) as srv:
        yield srv


@pytest.fixture(scope="module")
def source(api: httpx.Client) -> dict[str, Any]:
    body = zipped({f"f{i}.png": png(seed=i) for i in range(3)})
    r = api.post("/api/sources", params={"filename": "walk.zip"}, content=body)
    assert r.status_code == 201, r.text
    return r.json()


def snapshot(api: httpx.Client, server: LiveServer) -> tuple[list, list[str], list[str]]:
    data = Path(server.settings.data_dir)
    return (
        api.get("/api/sources").json(),
        sorted(p.name for p in (data / "sources").iterdir()),
        sorted(p.name for p in (data / "uploads").iterdir()),
    )


def refused(api: httpx.Client, server: LiveServer, status: int, send: Any) -> str:
    """Run ``send()``; assert the status and an unchanged catalogue; return the reason."""
    before = snapshot(api, server)
    r = send()
    assert r.status_code == status, r.text
    assert snapshot(api, server) == before and before[2] == []
    detail = r.json()["detail"]
    assert str(server.settings.data_dir) not in str(detail)
    return str(detail)


# --------------------------------------------------------------------------- sizes
def test_multipart_and_chunked_uploads_over_the_limit_are_413(
    api: httpx.Client, server: LiveServer
) -> None:
    big = b"\0" * ((LIMIT_MB + 2) << 20)
    files = {"file": ("drive.mp4", big, "video/mp4")}
    detail = refused(api, server, 413, lambda: api.post("/api/sources", files=files))
    assert detail == f"upload exceeds {LIMIT_MB} MB"

    def chunks() -> Iterator[bytes]:  # no Content-Length: the limit is counted on arrival
        for _ in range(LIMIT_MB + 2):
            yield b"\0" * (1 << 20)

    raw = lambda: api.post("/api/sources", params={"filename": "d.mp4"}, content=chunks())  # noqa: E731
    assert refused(api, server, 413, raw) == f"upload exceeds {LIMIT_MB} MB"


def test_a_track_over_the_limit_is_413_and_keeps_the_old_track(
    api: httpx.Client, server: LiveServer, source: dict
) -> None:
    url = f"/api/sources/{source['id']}/track"
    old = b"t_s,x_m,y_m\n0,0,0\n1,1,0\n2,2,0\n"
    r = api.put(url, params={"filename": "old.csv"}, content=old)
    assert r.status_code == 200 and r.json()["has_track"], r.text
    folder = Path(server.settings.data_dir) / "sources" / source["id"]
    kept = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    assert old in kept.values()  # the source really has a track to keep
    body = b"t_s,x_m,y_m\n" + b"0,0,0\n" * ((LIMIT_MB << 20) // 6 + 10)
    put = lambda: api.put(url, params={"filename": "big.csv"}, content=body)  # noqa: E731
    refused(api, server, 413, put)
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == kept
    assert api.get(f"/api/sources/{source['id']}").json()["has_track"]


def test_a_track_file_over_64_mib_is_refused_before_it_is_read(tmp_path: Path) -> None:
    p = tmp_path / "huge.csv"
    with p.open("wb") as fh:  # sparse: a "billion rows" file without writing them
        fh.write(b"t_s,x_m,y_m\n")
        fh.truncate(MAX_TRACK_BYTES + 1)
    with pytest.raises(InputError, match="track file is 64 MiB, the limit is 64 MiB"):
        read_track(p)


# --------------------------------------------------------------------------- names
@pytest.mark.parametrize("name", ["../evil.mp4", "a/b.mp4", "C:\\drive\\x.mp4", "/etc/x.mp4"])
def test_file_names_with_path_separators_are_422(
    api: httpx.Client, server: LiveServer, source: dict, name: str
) -> None:
    raw = lambda: api.post("/api/sources", params={"filename": name}, content=b"x")  # noqa: E731
    detail = refused(api, server, 422, raw)
    assert detail == f"filename: {name!r} holds a path separator; give a plain file name"
    multi = lambda: api.post("/api/sources", files={"file": (name, b"x")})  # noqa: E731
    # the multipart parser may already cut a part's file name to its base name
    detail = refused(api, server, 422, multi)
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    assert "path separator" in detail or detail.startswith(f"{base}: not a video file")
    url = f"/api/sources/{source['id']}/track"
    track = lambda: api.put(url, params={"filename": name[:-4] + ".csv"}, content=b"x")  # noqa: E731
    assert "path separator" in refused(api, server, 422, track)


# --------------------------------------------------------------------------- zips
def test_zip_member_paths_never_reach_the_disk(api: httpx.Client, server: LiveServer) -> None:
    names = ["../../outside.png", "/etc/abs.png", "C:\\Windows\\win.png", "sub/dir/deep.png"]
    body = zipped({n: png(seed=i) for i, n in enumerate(names)})
    r = api.post("/api/sources", params={"filename": "paths.zip"}, content=body)
    assert r.status_code == 201, r.text
    folder = Path(server.settings.data_dir) / "sources" / r.json()["id"] / "images"
    assert sorted(p.name for p in folder.iterdir()) == [
        "00000000_outside.png",
        "00000001_abs.png",
        "00000002_win.png",
        "00000003_deep.png",
    ]
    data = Path(server.settings.data_dir)
    assert not (data / "outside.png").exists() and not (data.parent / "outside.png").exists()
    assert api.delete(f"/api/sources/{r.json()['id']}").status_code == 204


def test_symlink_members_are_refused(api: httpx.Client, server: LiveServer) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("a.png", png())
        link = zipfile.ZipInfo("passwd.png")
        link.external_attr = 0o120777 << 16  # S_IFLNK
        zf.writestr(link, "/etc/passwd")
    send = lambda: api.post("/api/sources", params={"filename": "s.zip"}, content=buf.getvalue())  # noqa: E731
    assert refused(api, server, 422, send) == "s.zip: member 'passwd.png' is a symbolic link"


def test_zip_bombs_are_refused_by_ratio_and_by_expanded_size(
    api: httpx.Client, server: LiveServer
) -> None:
    bomb = zipped({"a.png": png(), "b.png": b"\0" * (300 << 20)})  # 300 MB in ~300 kB
    assert len(bomb) < 1 << 20
    send = lambda: api.post("/api/sources", params={"filename": "b.zip"}, content=bomb)  # noqa: E731
    detail = refused(api, server, 422, send)
    assert detail.startswith("b.zip: member 'b.png' expands ") and "zip bomb" in detail
    # low ratio (2 bits of entropy per byte), but expands past the upload limit
    rng = np.random.default_rng(0)
    dense = rng.integers(0, 4, (LIMIT_MB + 4) << 20, dtype=np.uint8).tobytes()
    wide = zipped({"a.png": png(), "c.png": dense})
    assert len(wide) < LIMIT_MB << 20
    send = lambda: api.post("/api/sources", params={"filename": "w.zip"}, content=wide)  # noqa: E731
    assert refused(api, server, 413, send) == (
        f"w.zip: expands to {(LIMIT_MB + 4)} MiB, over the {LIMIT_MB} MB limit"
    )


def test_sensor_folder_zips_get_the_same_bomb_and_link_checks(
    api: httpx.Client, server: LiveServer
) -> None:
    toml = b"[wheels]\n"  # which zip is a sensor folder: the one holding vehicle.toml
    bomb = zipped({"drive/vehicle.toml": toml, "drive/lidar.csv": b"\0" * (300 << 20)})
    send = lambda: api.post("/api/sources", params={"filename": "s.zip"}, content=bomb)  # noqa: E731
    detail = refused(api, server, 422, send)
    assert detail.startswith("s.zip: member 'drive/lidar.csv' expands ") and "zip bomb" in detail
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("drive/vehicle.toml", toml)
        link = zipfile.ZipInfo("drive/encoder.csv")
        link.external_attr = 0o120777 << 16  # S_IFLNK
        zf.writestr(link, "/etc/passwd")
    send = lambda: api.post("/api/sources", params={"filename": "l.zip"}, content=buf.getvalue())  # noqa: E731
    assert refused(api, server, 422, send) == (
        "l.zip: member 'drive/encoder.csv' is a symbolic link"
    )


def test_a_huge_second_image_is_refused_when_read_not_decoded(tmp_path: Path) -> None:
    (tmp_path / "a.png").write_bytes(png())
    (tmp_path / "b.png").write_bytes(png_header_only(20000, 20000))
    from vizloc.io.sources import open_source

    with open_source(tmp_path) as src, pytest.raises(InputError, match=r"b\.png") as err:
        src.read(1)
    assert "image is 20000x20000" in err.value.reason or "absurd" in err.value.reason


# --------------------------------------------------------------------------- hostile tracks
BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>
<gpx><trk><trkseg><trkpt lat="0" lon="0"><time>&lol3;</time></trkpt></trkseg></trk></gpx>
"""
EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE gpx [<!ENTITY x SYSTEM "file:///etc/passwd">]><gpx>&x;</gpx>
"""


@pytest.mark.parametrize(
    ("name", "body", "reason"),
    [
        ("bomb.gpx", BILLION_LAUGHS, "bomb.gpx:2: DOCTYPE declarations are not allowed in GPX"),
        ("ext.gpx", EXTERNAL, "ext.gpx:2: DOCTYPE declarations are not allowed in GPX"),
        (
            "nan.csv",
            "t_s,x_m,y_m\n0,0,0\n1,nan,0\n",
            "nan.csv:3: column 'x_m': 'nan' is not finite",
        ),
        (
            "inf.csv",
            "t_s,x_m,y_m\n0,0,0\n1,1e999,0\n",
            "inf.csv:3: column 'x_m': '1e999' is not finite",
        ),
        ("long.csv", "t_s,x_m,y_m\n0,0," + "9" * 200_000 + "\n", "long.csv:2: not a readable CSV"),
        ("bin.gpx", "\x00\x01\x02", "bin.gpx:1: malformed XML"),
        (
            "lat.gpx",
            '<gpx><trkpt lat="91" lon="0"/></gpx>',
            "lat.gpx:1: latitude 91.0 out of range",
        ),
    ],
)
def test_hostile_track_files_are_refused_naming_file_and_line(
    api: httpx.Client, server: LiveServer, source: dict, name: str, body: str, reason: str
) -> None:
    url = f"/api/sources/{source['id']}/track"
    put = lambda: api.put(url, params={"filename": name}, content=body.encode())  # noqa: E731
    assert refused(api, server, 422, put).startswith(reason)
    files = {"file": ("walk.zip", zipped({"a.png": png()})), "track": (name, body.encode())}
    multi = lambda: api.post("/api/sources", files=files)  # noqa: E731
    assert refused(api, server, 422, multi).startswith(reason)


# --------------------------------------------------------------------------- parameters
@pytest.mark.parametrize(
    ("method", "url", "kwargs", "field"),
    [
        ("get", "/api/sources/{src}/frames/0.jpg", {"params": {"width": 1}}, "width"),
        ("get", "/api/sources/{src}/frames/x.jpg", {}, "index"),
        ("post", "/api/maps", {"json": {"source_id": "{src}", "stride": 0}}, "stride"),
        ("post", "/api/maps", {"json": {"source_id": "{src}", "bogus": 1}}, "bogus"),
        (
            "post",
            "/api/runs",
            {"json": {"map_id": "m", "query_id": "q", "n_particles": 5}},
            "n_particles",
        ),
        (
            "post",
            "/api/runs",
            {"json": {"map_id": "m", "query_id": "q", "particles": 5}},
            "particles",
        ),
        ("put", "/api/views/view-000000000000/run", {"json": {"run_id": "r", "step": -1}}, "step"),
    ],
)
def test_invalid_parameters_are_422_naming_the_field(
    api: httpx.Client, source: dict, method: str, url: str, kwargs: dict, field: str
) -> None:
    fill = lambda v: v.replace("{src}", source["id"]) if isinstance(v, str) else v  # noqa: E731
    kw = {k: {n: fill(v) for n, v in d.items()} for k, d in kwargs.items()}
    r = api.request(method, url.replace("{src}", source["id"]), **kw)
    assert r.status_code == 422, r.text
    assert field in [e["loc"][-1] for e in r.json()["detail"]]


def test_frame_index_outside_the_source_is_404(api: httpx.Client, source: dict) -> None:
    r = api.get(f"/api/sources/{source['id']}/frames/3.jpg")
    assert r.status_code == 404 and r.json()["detail"] == "frame 3 is outside 0..2"


# --------------------------------------------------------------------------- full disk
@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 24 MiB tmpfs (we run as root, as CI does); unmounted afterwards."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mnt)], check=True)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def test_a_full_disk_is_507_and_nothing_is_half_written(small_disk: Path) -> None:
    with (
        LiveServer(Settings(data_dir=small_disk, viser=False)) as srv,
        httpx.Client(base_url=srv.url, timeout=60) as api,
    ):
        walk = api.post(
            "/api/sources", params={"filename": "w.zip"}, content=zipped({"a.png": png()})
        )
        assert walk.status_code == 201
        before = snapshot(api, srv)

        def chunks(mb: int) -> Iterator[bytes]:
            for _ in range(mb):
                yield b"\0" * (1 << 20)

        # announced size does not fit: refused before a byte is written
        r = api.post("/api/sources", params={"filename": "a.mp4"}, content=b"\0" * (20 << 20))
        assert r.status_code == 507 and "20 MiB" in r.json()["detail"]
        # no announced size: refused once the disk is down to the reserve
        r = api.post("/api/sources", params={"filename": "b.mp4"}, content=chunks(20))
        assert r.status_code == 507 and "MiB left; nothing was kept" in r.json()["detail"]
        # a track bigger than the whole disk: the write fails with ENOSPC, answered 507
        url = f"/api/sources/{walk.json()['id']}/track"
        r = api.put(url, params={"filename": "t.csv"}, content=chunks(30))
        assert r.status_code == 507, r.text
        assert r.json()["detail"].startswith("the data folder's disk is full (No space left")
        assert snapshot(api, srv) == before and before[2] == []
        assert not list((small_disk / "sources" / walk.json()["id"]).glob("*track*"))
        assert shutil.disk_usage(small_disk).free > FREE_SPACE_RESERVE


def test_the_cli_reports_a_full_disk_and_leaves_no_map(small_disk: Path, tmp_path: Path) -> None:
    drive = tmp_path / "drive"
    drive.mkdir()
    for i in range(40):
        (drive / f"f{i}.png").write_bytes(png(240, 320, seed=i))
    filler = small_disk / "filler"
    with filler.open("wb") as fh:  # leave ~200 kB free
        free = shutil.disk_usage(small_disk).free
        fh.write(b"\0" * (free - (200 << 10)))
    out = small_disk / "map"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vizloc.cli.main",
            "build-map",
            str(drive),
            "--spacing-m",
            "1",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 2, r.stderr
    assert "vizloc: error: the disk is full" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
