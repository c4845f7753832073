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


def serve_demo(folder: Path, settings: Settings | None = None) -> None:
    """Generate the demo drive into ``folder/drive`` (once), then serve the dashboard on it.

    The data folder is ``folder/data`` unless ``settings`` names one; an empty data folder is
    seeded with the map, a finished run and a live run (:func:`app.demo.seed_demo`), and a
    finished PF-SLAM run on the generated sensor drive ``folder/drive/slam``.
    """
    from vizloc.demo import ensure_sensor_drive
    from vizloc.synth import generate_drive

    folder = Path(folder)
    drive = folder / "drive"
    if not (drive / "manifest.json").is_file():
        generate_drive(drive)
    ensure_sensor_drive(drive)
    base = settings or Settings()
    if "data_dir" not in base.model_fields_set:
        base = base.model_copy(update={"data_dir": folder / "data"})
    serve(base, demo_drive=drive)
