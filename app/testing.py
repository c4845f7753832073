"""A real dashboard server on a loopback port, for tests and benchmarks (and their helpers).

``with LiveServer(settings) as srv: httpx.get(srv.url + "/api/sources")`` starts uvicorn in a
thread on a free port of 127.0.0.1 (and viser, if enabled) and stops both on exit.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import TracebackType

import uvicorn

from app.main import create_app
from app.scene import free_port
from app.settings import Settings

__all__ = ["LiveServer", "free_port", "vm_kb"]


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
