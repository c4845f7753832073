"""A real dashboard server on a loopback port, for tests and benchmarks (and their helpers).

``with LiveServer(settings) as srv: httpx.get(srv.url + "/api/sources")`` starts uvicorn in a
thread on a free port of 127.0.0.1 (and viser, if enabled) and stops both on exit.
:class:`ServerProcess` is ``python -m app`` as a subprocess instead, to be killed with
``kill -9`` and started again on the same data folder; :func:`catalogue_problems` says where
the catalogue and the data folder disagree afterwards.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx
import uvicorn

from app.catalog import Catalog
from app.main import create_app
from app.scene import free_port
from app.settings import Settings
from vizloc.route.keyframes import load_map

__all__ = [
    "LiveServer",
    "ServerProcess",
    "catalogue_problems",
    "free_port",
    "vm_kb",
    "worker_children",
]


class LiveServer:
    """uvicorn serving :func:`app.main.create_app` in a background thread."""

    def __init__(self, settings: Settings, demo_drive: Path | None = None) -> None:
        self.settings = settings.model_copy(update={"host": "127.0.0.1", "port": free_port()})
        self.app = create_app(self.settings, demo_drive)
        config = uvicorn.Config(
            self.app,
            host="127.0.0.1",
            port=self.settings.port,
            log_level="warning",
            ws="websockets-sansio",
            lifespan="on",
            timeout_graceful_shutdown=5,  # as app.serve: a socket left open does not hold it
        )
        self.server = uvicorn.Server(config)
        # a daemon: a server that does not stop fails its test (below), never hangs the process
        self.thread = threading.Thread(
            target=self.server.run, name="vizloc-test-server", daemon=True
        )
        self.url = f"http://127.0.0.1:{self.settings.port}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start")
            time.sleep(0.02)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.server.should_exit = True
        self.thread.join(60)
        if self.thread.is_alive():  # uvicorn still waits for a connection or a handler
            self.server.force_exit = True
            self.thread.join(10)
            raise RuntimeError(f"the test server at {self.url} did not stop within 60 s")


def vm_kb(pid: int, field: str) -> int:
    """A ``VmXXX`` line of ``/proc/PID/status`` in kB (``VmRSS`` now, ``VmHWM`` the peak)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise KeyError(field)


class ServerProcess:
    """``python -m app`` on a free loopback port with its own data folder (no viser), its log
    in ``data_dir``'s parent; ``env`` adds environment variables (``VIZLOC_…`` settings)."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None) -> None:
        self.data_dir = data_dir
        self.env = {"VIZLOC_VISER": "false", **(env or {})}
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = ""

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def start(self, timeout_s: float = 60) -> ServerProcess:
        """Start it (on a new port) and wait until it answers."""
        port = free_port()
        self.data_dir.parent.mkdir(parents=True, exist_ok=True)
        with open(self.data_dir.parent / f"server-{port}.log", "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "app",
                    "--port",
                    str(port),
                    "--data-dir",
                    str(self.data_dir),
                ],
                env={**os.environ, **self.env},
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        self.url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited ({self.proc.returncode})")
            try:
                if httpx.get(self.url + "/api/sources", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.1)

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        if self.proc.wait(30) != -signal.SIGKILL:
            raise RuntimeError(f"the server ended with {self.proc.returncode}, not by SIGKILL")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def worker_children(pid: int) -> list[int]:
    """The run-worker child processes (``python -m vizloc.run.child_iter``) of process ``pid``."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children = (task / "children").read_text().split()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        for child in children:
            try:
                cmd = Path(f"/proc/{child}/cmdline").read_bytes()
            except FileNotFoundError:  # ended meanwhile
                continue
            if b"vizloc.run.child_iter" in cmd:
                out.append(int(child))
    return out


def catalogue_problems(data: Path) -> list[str]:
    """Where the catalogue of the (stopped or idle) data folder ``data`` and its folders
    disagree: a source row without its files or a source folder without a row, leftovers in
    ``uploads/`` or of map builds, a ``done`` map that does not load with its key-frame count,
    a map folder of a map that is not done. Empty when everything agrees."""
    cat = Catalog(data / "catalog.sqlite")
    problems = []
    rows = {r["id"]: r for r in cat.list_sources()}
    folders = sorted(p.name for p in (data / "sources").iterdir())
    if folders != sorted(rows):
        problems.append(f"source folders {folders} vs rows {sorted(rows)}")
    problems += [
        f"{r['id']}: {r['path']} is gone" for r in rows.values() if not Path(r["path"]).exists()
    ]
    problems += [f"uploads/{p.name} left" for p in (data / "uploads").iterdir()]
    problems += [f"maps/{p.name} left" for p in (data / "maps").iterdir() if p.name.startswith(".")]
    for m in cat.list_maps():
        folder = data / "maps" / m["id"]
        if m["status"] == "done":
            size = load_map(folder).size
            if not size == m["keyframes"] > 0:
                problems.append(f"map {m['id']}: {size} key frames, catalogued {m['keyframes']}")
        elif folder.exists():
            problems.append(f"map {m['id']} is {m['status']} but has a folder")
    return problems


def viser_camera_message(width: int = 640, height: int = 480) -> dict[str, Any]:
    """The first message viser's browser client sends: its camera (viser registers the client
    on it). A test or bench that speaks viser's WebSocket protocol sends it first."""
    return {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [1.5, -2.5, 3.5],
        "fov": 1.0,
        "near": 0.01,
        "far": 1000.0,
        "image_height": height,
        "image_width": width,
        "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, 0.0, 1.0],
    }
