"""Bounded resources: 500 runs' worth of reads under ``ulimit -n 200``, and the oldest socket
evicted beyond the bound (issue #17 item 2).

The descriptor test runs a real ``vizloc serve`` process started with ``RLIMIT_NOFILE`` 200
(``resource.setrlimit`` in ``preexec_fn``) on a data folder of 500 finished runs: one real run
made through the API, its folder copied 499 times and catalogued (real files, real SQLite).
Each run is read as the run player reads it (a step, the series); every answer must be 200,
and the server's open descriptors (``/proc/<pid>/fd``) stay under the bound of the store cache.
"""

from __future__ import annotations

import asyncio
import io
import os
import resource
import shutil
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import websockets
from helpers import wait_status

from app.catalog import Catalog, new_id
from app.settings import Settings
from app.state import MAX_OPEN_STORES
from app.testing import LiveServer, free_port

RUNS = 500
NOFILE = 200


def _zip(n: int = 12) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(n):
            img = np.random.default_rng(i).integers(0, 255, (48, 64, 3), dtype=np.uint8)
            zf.writestr(f"f{i:02d}.png", cv2.imencode(".png", img)[1].tobytes())
    return buf.getvalue()


@pytest.fixture(scope="module")
def many_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """A data folder with ``RUNS`` finished runs (one computed, the others its copies)."""
    data = tmp_path_factory.mktemp("bounded-data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as api:
            r = api.post("/api/sources", params={"filename": "walk.zip"}, content=_zip())
            assert r.status_code == 201, r.text
            src = r.json()
            r = api.post("/api/maps", json={"source_id": src["id"], "spacing_m": 1.0})
            mp = wait_status(api, f"/api/maps/{r.json()['id']}", "done")
            body = {"map_id": mp["id"], "query_id": src["id"], "n_particles": 20}
            run = wait_status(
                api, f"/api/runs/{api.post('/api/runs', json=body).json()['id']}", "done"
            )
    catalog = Catalog(data / "catalog.sqlite")
    row = catalog.get_run(run["id"])
    assert row is not None
    ids = [run["id"]]
    for _ in range(RUNS - 1):
        rid = new_id("run")
        shutil.copytree(data / "runs" / run["id"], data / "runs" / rid)
        fields = {k: v for k, v in row.items() if k not in ("id", "path")}
        catalog.add_run(id=rid, path=str(data / "runs" / rid), **fields)
        ids.append(rid)
    return data, ids


def _limit_descriptors() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (NOFILE, NOFILE))


@pytest.fixture(scope="module")
def low_ulimit_server(many_runs: tuple[Path, list[str]], tmp_path_factory: Any) -> Iterator[Any]:
    data, _ = many_runs
    port = free_port()
    log = (tmp_path_factory.mktemp("bounded-log") / "serve.txt").open("w+")
    env = {**os.environ, "VIZLOC_VISER": "false"}
    cmd = [
        sys.executable,
        "-m",
        "vizloc.cli",
        "serve",
        "--port",
        str(port),
        "--data-dir",
        str(data),
    ]
    proc = subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=_limit_descriptors
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, Path(log.name).read_text()
            try:
                httpx.get(url + "/api/config", timeout=5)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "vizloc serve did not start"
                time.sleep(0.2)
        yield proc, url, log
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def test_500_runs_of_reads_under_ulimit_200(
    low_ulimit_server: Any, many_runs: tuple[Path, list[str]]
) -> None:
    proc, url, log = low_ulimit_server
    _, ids = many_runs
    limits = Path(f"/proc/{proc.pid}/limits").read_text()
    assert any(
        line.startswith("Max open files") and f" {NOFILE} " in line for line in limits.splitlines()
    )
    start = _fds(proc.pid)
    most = start
    with httpx.Client(base_url=url, timeout=60) as api:
        for i, rid in enumerate(ids):
            step = api.get(f"/api/runs/{rid}/steps/0")
            assert step.status_code == 200, (i, step.text, Path(log.name).read_text()[-2000:])
            series = api.get(f"/api/runs/{rid}/series")
            assert series.status_code == 200, (i, series.text)
            most = max(most, _fds(proc.pid))
        for path in ("/", "/api/sources", "/api/runs"):
            assert api.get(path).status_code == 200, path
    print(f"server descriptors: {start} at start, at most {most} over {len(ids)} runs read")
    assert most <= start + 2 * MAX_OPEN_STORES + 16, (start, most)


# -- sockets ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("sockets-data")
    settings = Settings(data_dir=data, viser_port=free_port(), max_live=2, max_viewers=1)
    with LiveServer(settings) as srv:
        yield srv


def test_the_oldest_live_socket_is_evicted_beyond_the_bound(small_server: LiveServer) -> None:
    srv = small_server
    with httpx.Client(base_url=srv.url, timeout=60) as api:
        src = api.post("/api/sources", params={"filename": "w.zip"}, content=_zip()).json()
        r = api.post("/api/maps", json={"source_id": src["id"], "spacing_m": 1.0})
        mp = wait_status(api, f"/api/maps/{r.json()['id']}", "done")
        body = {"map_id": mp["id"], "query_id": src["id"], "n_particles": 20, "start_paused": True}
        run = api.post("/api/runs", json=body).json()
        wait_status(api, f"/api/runs/{run['id']}", "paused")
    url = srv.url.replace("http://", "ws://") + f"/api/runs/{run['id']}/live"

    async def session() -> tuple[int | None, str | None, list[bool]]:
        first = await websockets.connect(url, open_timeout=10)
        await first.recv()  # its status message: the handler runs
        others = [await websockets.connect(url, open_timeout=10) for _ in range(2)]
        for ws in others:
            await ws.recv()
        try:
            await asyncio.wait_for(first.recv(), 10)
        except websockets.ConnectionClosed:
            pass
        alive = [ws.close_code is None for ws in others]
        for ws in others:
            await ws.close()
        return first.close_code, first.close_reason, alive

    code, reason, alive = asyncio.run(session())
    assert code == 1013 and reason is not None and "more than 2 live sockets" in reason
    assert alive == [True, True]


def _established_to(port: int) -> int:
    """Open TCP connections whose server side is 127.0.0.1:``port`` (``/proc/net/tcp``)."""
    rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
    local = f"0100007F:{port:04X}"
    return sum(1 for r in rows if r.split()[1] == local and r.split()[3] == "01")


def test_the_oldest_3d_view_is_evicted_beyond_the_bound(small_server: LiveServer) -> None:
    """Each viewer is a relay and a socket to viser (a viser client): beyond the bound the
    oldest viewer is closed, and so is its socket to viser."""
    srv = small_server
    url = srv.url.replace("http://", "ws://") + "/viser"
    import viser

    proto = [websockets.Subprotocol(f"viser-v{viser.__version__}")]
    viser_port = srv.app.state.vizloc.presenter.port

    async def settle(want: int) -> int:
        deadline = time.monotonic() + 10
        while _established_to(viser_port) != want and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return _established_to(viser_port)

    async def session() -> tuple[int | None, int, int]:
        first = await websockets.connect(url, subprotocols=proto, open_timeout=10, max_size=None)
        await first.recv()
        one = await settle(1)
        second = await websockets.connect(url, subprotocols=proto, open_timeout=10, max_size=None)
        await second.recv()
        with pytest.raises(websockets.ConnectionClosed):
            for _ in range(1000):  # viser keeps sending; the close frame comes after those
                await asyncio.wait_for(first.recv(), 10)
        after = await settle(1)
        await second.close()
        return first.close_code, one, after

    code, one, after = asyncio.run(session())
    assert code == 1013
    assert (one, after) == (1, 1)  # the evicted viewer's socket to viser was closed


def test_a_live_socket_of_a_paused_run_ends_when_its_client_leaves(tmp_path: Path) -> None:
    """The handler of a paused run's live socket only polls (nothing to send); once its
    client has gone it must end, or the server waits for it at shutdown (60 s here before)."""
    srv = LiveServer(Settings(data_dir=tmp_path, viser=False))
    with srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        src = api.post("/api/sources", params={"filename": "w.zip"}, content=_zip()).json()
        r = api.post("/api/maps", json={"source_id": src["id"], "spacing_m": 1.0})
        mp = wait_status(api, f"/api/maps/{r.json()['id']}", "done")
        body = {"map_id": mp["id"], "query_id": src["id"], "n_particles": 20, "start_paused": True}
        run = api.post("/api/runs", json=body).json()
        wait_status(api, f"/api/runs/{run['id']}", "paused")
        url = srv.url.replace("http://", "ws://") + f"/api/runs/{run['id']}/live"

        async def visit() -> None:
            async with websockets.connect(url, open_timeout=10) as ws:
                await ws.recv()

        for _ in range(3):
            asyncio.run(visit())
        stopping = time.monotonic()
    took = time.monotonic() - stopping
    assert not srv.thread.is_alive() and took < 15, f"shutdown took {took:.1f} s"
