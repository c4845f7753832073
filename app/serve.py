"""``serve(settings)``: run the API (uvicorn) and the viser view in one process until Ctrl-C."""

from __future__ import annotations

import uvicorn

from app.main import create_app
from app.settings import Settings


def serve(settings: Settings | None = None) -> None:
    """Serve the dashboard on ``settings.host:settings.port`` (viser on ``viser_port``)."""
    settings = settings or Settings()
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        ws="websockets-sansio",
    )
    uvicorn.Server(config).run()
