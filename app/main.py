"""``create_app(settings)``: the FastAPI application of the dashboard.

The lifespan opens the data folder (catalogue, job runner) and, unless ``settings.viser`` is
false, starts the viser presenter on ``127.0.0.1:settings.viser_port`` (its own thread; always
loopback, the pages reach it through ``/viser/``, :mod:`app.viser_proxy`); at shutdown it
cancels the jobs and stops viser. The pages in ``static/`` are served at ``/``. Every request
first passes :class:`app.security.RequestGuard` (``Host``, origin, security headers); with a
token (``settings.token``; required off loopback) then :class:`app.auth.TokenAuth`.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from app import viser_proxy
from app.auth import TokenAuth, document_token, is_loopback
from app.bundles import BundleJobs
from app.catalog import ReferenceGone
from app.clips import ClipJobs
from app.kinds import all_adapters
from app.limits import install_disk_full_handler
from app.openapi_doc import complete_openapi
from app.routes import compare, maps, media, runs, sources, steps, sweeps, system, views
from app.security import HostPolicy, RequestGuard, document_guard
from app.settings import Settings
from app.sockets import SocketLimit
from app.state import AppState, CorruptRun
from app.sweeps import SweepRunner
from vizloc.errors import InputError, VizlocError

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def public_error(exc: VizlocError) -> str:
    """The error for a client: a bad file is named by its file name, never its server path."""
    if isinstance(exc, InputError):
        name = Path(exc.path).name
        return (
            f"{name}:{exc.line}: {exc.reason}" if exc.line is not None else f"{name}: {exc.reason}"
        )
    return str(exc)


def create_app(settings: Settings | None = None, demo_drive: Path | None = None) -> FastAPI:
    """The dashboard app; nothing starts until the ASGI lifespan runs.

    ``demo_drive``: a ``vizloc synth`` folder; when the catalogue is empty at start-up it is
    seeded in the background with :func:`app.demo.seed_demo` (map, a finished and a live run).
    """
    settings = settings or Settings()
    if settings.token is None and not is_loopback(settings.host):
        raise ValueError(
            f"{settings.host} is not a loopback address: a token is required "
            "(app.auth.with_token makes one)"
        )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state = AppState(settings)
        if settings.viser:
            from app.scene_views import Presenter

            viser_proxy.install_gate()  # viser's port answers only the /viser proxy
            # views beyond the sockets: a tab reloading, a view made before its socket opens
            views = 2 * settings.max_viewers
            state.presenter = Presenter("127.0.0.1", settings.viser_port, max_views=views)
        app.state.vizloc = state
        app.state.vizloc_sweeps = sweep_runner = SweepRunner(state)
        seeder = None
        if demo_drive is not None and not state.catalog.list_sources():
            from app.demo import seed_demo

            seeder = threading.Thread(
                target=seed_demo, args=(state, demo_drive), name="vizloc-demo", daemon=True
            )
            seeder.start()
        try:
            yield
        finally:
            sweep_runner.shutdown()  # before the jobs: a sweep may wait for a map build
            app.state.clip_jobs.stop_all()
            app.state.bundle_jobs.stop_all()
            state.close()
            if seeder is not None:
                seeder.join(30)
            if state.presenter is not None:
                state.presenter.stop()

    app = FastAPI(
        title="vizloc dashboard",
        summary="Upload drives, build maps, run and scrub the route particle filter.",
        version="0.1.0",
        lifespan=lifespan,
    )
    app.state.clip_jobs = ClipJobs()
    app.state.bundle_jobs = BundleJobs()

    @app.exception_handler(VizlocError)
    async def vizloc_error(request: Request, exc: VizlocError) -> JSONResponse:
        return JSONResponse({"detail": public_error(exc)}, status_code=422)

    @app.exception_handler(ReferenceGone)
    async def reference_gone(request: Request, exc: ReferenceGone) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(CorruptRun)
    async def corrupt_run(request: Request, exc: CorruptRun) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    install_disk_full_handler(app)
    complete_openapi(app)
    for module in (sources, maps, runs, steps, compare, sweeps, system, media, views, viser_proxy):
        app.include_router(module.router)
    for kind in all_adapters():  # the routes of one run kind only
        app.include_router(kind.router)
    # innermost of the three: only sockets that passed the checks count against the bound
    app.add_middleware(
        SocketLimit, limits={"viser": settings.max_viewers, "live": settings.max_live}
    )
    if settings.token is not None:
        app.add_middleware(TokenAuth, token=settings.token.get_secret_value(), port=settings.port)
        document_token(app)
    app.add_middleware(RequestGuard, policy=HostPolicy.from_settings(settings))  # outermost
    document_guard(app)
    app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app
