"""A multi-hundred-MB raw upload streams to disk: the server's peak RSS barely moves.

The server is a real ``python -m app`` subprocess (uvicorn on a loopback port, viser off), so
its ``VmHWM`` (peak resident set, ``/proc/PID/status``) is the server's alone. The body is
300 MB that is not a video: the route streams it to ``uploads/``, probes it, replies 422 and
removes it; the catalogue stays empty.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from helpers import png_header_only, zipped

from app.testing import free_port, vm_kb

ROOT = Path(__file__).resolve().parent.parent
BODY_MB = 300
CHUNK = 1 << 20  # 1 MiB per write from the client


@pytest.fixture()
def server(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, Path]]:
    data = tmp_path / "data"
    port = free_port()
    env = {**os.environ, "VIZLOC_VISER": "false"}
    cmd = [sys.executable, "-m", "app", "--port", str(port), "--data-dir", str(data)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            assert proc.poll() is None, "the server exited at start-up"
            assert time.monotonic() < deadline, "the server did not start within 30 s"
            try:
                if httpx.get(url + "/api/sources", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        yield proc, url, data
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _body(total_mb: int) -> Iterator[bytes]:
    chunk = os.urandom(CHUNK)
    for _ in range(total_mb):
        yield chunk


def test_300_mb_raw_upload_raises_server_peak_rss_by_under_a_tenth_of_the_body(
    server: tuple[subprocess.Popen[bytes], str, Path],
) -> None:
    proc, url, data = server
    with httpx.Client(base_url=url, timeout=60) as api:
        api.get("/api/sources")  # one request served before the baseline
        before_kb = vm_kb(proc.pid, "VmHWM")
        started = time.perf_counter()
        r = api.post(
            "/api/sources",
            params={"filename": "big.mp4"},
            content=_body(BODY_MB),
            headers={"content-type": "application/octet-stream"},
        )
        elapsed_s = time.perf_counter() - started
        after_kb = vm_kb(proc.pid, "VmHWM")
        listed = api.get("/api/sources").json()
    assert r.status_code == 422, r.text
    assert "big.mp4" in r.json()["detail"]
    growth_mb = (after_kb - before_kb) / 1024
    assert growth_mb < BODY_MB / 10, f"peak RSS grew {growth_mb:.0f} MB for a {BODY_MB} MB body"
    assert listed == []
    assert list((data / "uploads").iterdir()) == []  # the rejected body was removed
    assert BODY_MB / elapsed_s > 30, f"{BODY_MB / elapsed_s:.0f} MB/s"


DECODE_FRAMES = 600  # 640×480: 553 MB of decoded BGR frames in all


def _h264_640(path: Path, frames: int) -> None:
    """An H.264 mp4 of moving noise (PyAV's libx264): every frame differs."""
    import av
    import numpy as np

    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (480, 640 + frames, 3), dtype=np.uint8)
    with av.open(str(path), "w") as box:
        st = box.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = 640, 480, "yuv420p"
        st.options = {"preset": "ultrafast"}
        for i in range(frames):
            img = np.ascontiguousarray(noise[:, i : i + 640])
            for packet in st.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                box.mux(packet)
        for packet in st.encode():
            box.mux(packet)


def test_decoding_an_upload_on_arrival_keeps_the_server_memory_flat(
    server: tuple[subprocess.Popen[bytes], str, Path], tmp_path: Path
) -> None:
    """Every frame of an upload is decoded before it is catalogued (a bad frame refuses it),
    one frame at a time: the server's peak RSS grows by a few frames, not the drive."""
    proc, url, _ = server
    video = tmp_path / "long.mp4"
    _h264_640(video, DECODE_FRAMES)
    all_frames_mb = DECODE_FRAMES * 640 * 480 * 3 / 2**20
    with httpx.Client(base_url=url, timeout=120) as api:
        api.get("/api/sources")
        before_kb = vm_kb(proc.pid, "VmHWM")
        r = api.post("/api/sources", params={"filename": video.name}, content=video.read_bytes())
        after_kb = vm_kb(proc.pid, "VmHWM")
    assert r.status_code == 201, r.text
    assert r.json()["frames"] == DECODE_FRAMES
    growth_mb = (after_kb - before_kb) / 1024
    print(f"peak RSS +{growth_mb:.0f} MB decoding {all_frames_mb:.0f} MB of frames")
    assert growth_mb < all_frames_mb / 8, f"peak RSS grew {growth_mb:.0f} MB"


@pytest.mark.parametrize(
    ("w", "h", "reason"),
    [
        (8000, 8000, "absurd frame size 8000x8000: 64 M pixels, the limit is 50 M"),
        (20000, 20000, "absurd frame size: the header announces over 179 M pixels"),
    ],
)
def test_absurd_image_sizes_are_refused_from_the_header_before_decoding(
    server: tuple[subprocess.Popen[bytes], str, Path], w: int, h: int, reason: str
) -> None:
    """A zip of one PNG of a few kB whose header announces ``w``×``h``: refused from the
    header. Measured in the server's own fresh process, whose peak is its own."""
    proc, url, data = server
    body = zipped({"huge.png": png_header_only(w, h)})
    with httpx.Client(base_url=url, timeout=60) as api:
        api.get("/api/sources")
        before_kb = vm_kb(proc.pid, "VmHWM")
        r = api.post("/api/sources", params={"filename": "h.zip"}, content=body)
        after_kb = vm_kb(proc.pid, "VmHWM")
        listed = api.get("/api/sources").json()
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(f"h.zip/00000000_huge.png: {reason}")
    assert listed == [] and list((data / "uploads").iterdir()) == []
    # decoding would need w·h·3 bytes (192 MB / 1.2 GB); the peak grows by far less
    decoded_kb = w * h * 3 // 1024
    growth_kb = after_kb - before_kb
    print(f"{w}x{h}: peak RSS +{growth_kb / 1024:.1f} MB ({decoded_kb / 1024:.0f} MB decoded)")
    assert growth_kb < decoded_kb // 20
