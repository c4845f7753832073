"""``serve(settings)``: run the API (uvicorn) and the viser view in one process until Ctrl-C."""

from __future__ import annotations

from pathlib import Path

import uvicorn

from app.main import create_app
from app.settings import Settings


def serve(settings: Settings | None = None, demo_drive: Path | None = None) -> None:
    """Serve the dashboard on ``settings.host:settings.port`` (viser on ``viser_port``).

    ``demo_drive`` (a ``vizloc synth`` folder) seeds an empty data folder with the demo: the
    map, one finished run and one computing live (see :mod:`app.demo`).
    """
    settings = settings or Settings()
    config = uvicorn.Config(
        create_app(settings, demo_drive),
        host=settings.host,
        port=settings.port,
        log_level="info",
        ws="websockets-sansio",
    )
    uvicorn.Server(config).run()
