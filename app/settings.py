"""Dashboard settings from ``VIZLOC_*`` environment variables (pydantic-settings).

=======================  ==============  ===================================================
variable                 default         meaning
=======================  ==============  ===================================================
``VIZLOC_HOST``          ``127.0.0.1``   interface of the API and the viser server (loopback)
``VIZLOC_PORT``          ``8000``        API / pages port
``VIZLOC_VISER_PORT``    ``8080``        viser port (viser moves to the next free one)
``VIZLOC_VISER``         ``true``        start the viser 3-D view at all
``VIZLOC_DATA_DIR``      ``vizloc-data`` data folder: ``catalog.sqlite``, sources, maps, runs
``VIZLOC_MAX_JOBS``      ``2``           map builds and runs computing at once
``VIZLOC_MAX_UPLOAD_MB`` ``65536``       largest accepted upload
``VIZLOC_TOKEN``         (none)          access token; off loopback one is generated if unset
``VIZLOC_MAX_VIEWERS``   ``16``          open 3-D views (``/viser`` sockets); the oldest goes;
                                         twice as many views are kept (app.scene_views)
``VIZLOC_MAX_LIVE``      ``64``          open live sockets of runs; the oldest goes
``VIZLOC_ALLOWED_HOSTS`` (none)          more names the ``Host`` header may carry, comma-
                                         separated (``dash.lan,.vpn.example``: a leading dot
                                         takes every name under it); see app.security
=======================  ==============  ===================================================

``VIZLOC_CHECKPOINT_EVERY`` (default 50) and ``VIZLOC_CHECKPOINT_MIN_S`` (default 1.0): a run
writes its resume checkpoint every that many steps but at most once per that many seconds.
``VIZLOC_SWEEP_WORKERS`` (default 1): trials of the dashboard's sweeps computing at once (Ray
workers; one sweep computes at a time); ``VIZLOC_SWEEP_ADDRESS`` (default none: a local Ray):
the Ray cluster its trials run on (``auto``, ``ray://HOST:PORT``, ``HOST:PORT``).
``VIZLOC_SCENE_GRID_EVERY`` (default 10): a SLAM run's 3-D view shows the occupancy grid of
every that many steps (the image is most of a step's cost; app.scene_slam); 1 = every step.
``VIZLOC_RUN_WORKER`` (default ``process``): a visual run's filter computes in a child process
(two runs and the server's requests then use separate cores), or ``thread`` on the job's thread.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

_TOKEN_RE = re.compile(r"[A-Za-z0-9_.~-]{16,}")
# a DNS name (labels of letters, digits and hyphens), optionally with a leading dot
_HOST_NAME_RE = re.compile(
    r"\.?([a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?)(\.[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?)*"
)


class Settings(BaseSettings):
    """Where the dashboard listens and keeps its data."""

    model_config = SettingsConfigDict(env_prefix="VIZLOC_", frozen=True)

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    viser_port: Annotated[int, Field(ge=1, le=65535)] = 8080
    viser: bool = True
    data_dir: Path = Path("vizloc-data")
    max_jobs: Annotated[int, Field(ge=1, le=64)] = 2
    max_upload_mb: Annotated[int, Field(ge=1)] = 65536
    max_viewers: Annotated[int, Field(ge=1, le=1024)] = 16
    max_live: Annotated[int, Field(ge=1, le=4096)] = 64
    scene_grid_every: Annotated[int, Field(ge=1, le=100_000)] = 10
    token: SecretStr | None = None
    # names a browser may use for this dashboard besides its bound address (app.security)
    allowed_hosts: Annotated[tuple[str, ...], NoDecode] = ()

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, v: object) -> object:
        """``"a.lan, .vpn.example"`` → ``("a.lan", ".vpn.example")`` (lower case, no port)."""
        if isinstance(v, str):
            v = [part for part in v.split(",") if part.strip()]
        if isinstance(v, list | tuple):
            out = []
            for item in v:
                if not isinstance(item, str):
                    raise ValueError("a host name must be a string")
                name = item.strip().lower().rstrip(".")
                if not _HOST_NAME_RE.fullmatch(name) or name == ".":
                    raise ValueError(
                        f"{item!r} is not a host name (letters, digits, '-' and '.'; no port, "
                        "no '*'; a leading '.' takes every name under it)"
                    )
                out.append(name)
            return tuple(out)
        return v

    @field_validator("token")
    @classmethod
    def _token_is_url_safe(cls, v: SecretStr | None) -> SecretStr | None:
        """At least 16 URL-safe characters (it travels in a URL, a header and a cookie)."""
        if v is not None and not _TOKEN_RE.fullmatch(v.get_secret_value()):
            raise ValueError("the token needs at least 16 characters of A-Z a-z 0-9 - _ . ~")
        return v

    checkpoint_every: Annotated[int, Field(ge=1, le=100_000)] = 50
    checkpoint_min_s: Annotated[float, Field(ge=0, le=3600)] = 1.0
    # Where a visual run's filter computes: in a child process (runs and requests do not
    # share one GIL) or on the job's thread.
    run_worker: Literal["process", "thread"] = "process"
    sweep_workers: Annotated[int, Field(ge=1, le=1024)] = 1
    sweep_address: str | None = None
