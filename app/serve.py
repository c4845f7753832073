"""``serve(settings)``: run the API (uvicorn) and the viser view in one process until Ctrl-C."""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import uvicorn

from app.auth import RedactToken, is_loopback, with_token
from app.main import create_app
from app.settings import Settings


def access_message(settings: Settings, generated: bool) -> str:
    """The one console line about access: where to open the dashboard, with which token."""
    host = settings.host
    if host in ("0.0.0.0", "::", ""):  # every interface: name this machine instead
        host = socket.gethostname()
    base = f"http://{host}:{settings.port}/"
    if settings.token is None:
        return f"vizloc: dashboard at {base} (loopback only, no token)"
    if generated:
        token = settings.token.get_secret_value()
        return (
            f"vizloc: dashboard at {base} - open {base}?token={token} once "
            "(scripts: 'Authorization: Bearer <token>'); set VIZLOC_TOKEN to keep a token"
        )
    where = "" if is_loopback(settings.host) else " (required off loopback)"
    return f"vizloc: dashboard at {base} - open it with ?token=<your VIZLOC_TOKEN>{where}"


def serve(settings: Settings | None = None, demo_drive: Path | None = None) -> None:
    """Serve the dashboard on ``settings.host:settings.port`` (viser on ``viser_port``).

    ``demo_drive`` (a ``vizloc synth`` folder) seeds an empty data folder with the demo: the
    map, one finished run and one computing live (see :mod:`app.demo`).
    """
    settings, generated = with_token(settings or Settings())
    config = uvicorn.Config(
        create_app(settings, demo_drive),
        host=settings.host,
        port=settings.port,
        log_level="info",
        ws="websockets-sansio",
        # on shutdown, live sockets and 3-D views get 5 s to close, then the runs are stopped
        timeout_graceful_shutdown=5,
    )
    logging.getLogger("uvicorn.access").addFilter(RedactToken())
    print(access_message(settings, generated), flush=True)
    uvicorn.Server(config).run()


def serve_demo(folder: Path, settings: Settings | None = None) -> None:
    """Generate the demo drive into ``folder/drive`` (once), then serve the dashboard on it.

    The data folder is ``folder/data`` unless ``settings`` names one; an empty data folder is
    seeded with the map, a finished run and a live run (:func:`app.demo.seed_demo`), and a
    finished PF-SLAM run on the generated sensor drive ``folder/drive/slam``.
    """
    from vizloc.synth.demo import DEMO_DRIVE, ensure_sensor_drive
    from vizloc.synth.drive import generate_drive

    folder = Path(folder)
    drive = folder / "drive"
    if not (drive / "manifest.json").is_file():
        generate_drive(drive, DEMO_DRIVE)
    ensure_sensor_drive(drive)
    base = settings or Settings()
    if "data_dir" not in base.model_fields_set:
        base = base.model_copy(update={"data_dir": folder / "data"})
    serve(base, demo_drive=drive)
