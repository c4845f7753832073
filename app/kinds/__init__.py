"""Run-kind adapters: everything the web layer does differently for a kind of run, in one place.

One adapter per kind (:mod:`app.kinds.visual`, :mod:`app.kinds.slam`), chosen once from the
run's catalogue row (:func:`adapter_of`); the routers, the job runner and the scene call it and
never branch on the kind. An adapter provides (:class:`KindAdapter`):

* ``start(state, body, run_id)``: the catalogue fields of a ``POST /api/runs`` body (422 naming
  the field) and the factory of its library run (:class:`vizloc.run.kinds.RunKind`; the job
  calls it, so loading a map never holds up the request);
* ``resume(state, row)``: the factory of a catalogued run's library run again (to resume it);
* ``step_response(state, row, store, k, rec, particles)``: the JSON bytes of ``GET …/steps/{k}``
  (``step_fields``: the record arrays it reads);
* ``particles_table(rec)``: ``(N, C)`` float32 rows and their column names (``particles.bin``);
* ``series(state, row, store)``: the per-step arrays of ``GET …/series`` (empty ones before
  the first step), the names of a live step's values;
* ``events(store)``: the run's automatic bookmarks (:mod:`vizloc.run.events`);
* ``summary(k, rec)``: one step of the live feed (``summary_fields``: the arrays it reads);
* ``show(view, state, row, store, k)`` (a tab's viewport, or the server's scene) and ``record(state, row, store, path)``: the viser
  layers of a step, a ``.viser`` recording;
* ``panels``: the run player's panels for the kind (the front end asks ``GET …/panels``);
* ``headline(row)``: what the run is on and its result in a few words (the runs table);
* ``source_kinds``: the kinds of source it runs on (a source's ``feeds``);
* ``router``: the routes that exist for this kind only (e.g. a SLAM step's grid image).

A third kind is one library kind module (:mod:`vizloc.run.kinds`), one adapter module here and
its line in :data:`ADAPTERS`, and one player panel in ``static/js``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from fastapi import APIRouter, HTTPException
from pydantic import BaseModel

from app.catalog import RunRow
from app.kinds import slam, visual
from app.scene import SceneView, Shown
from app.state import AppState
from vizloc.run.events import Event
from vizloc.run.kinds import Record, RunKind
from vizloc.run.store import RunStore


class KindAdapter(Protocol):
    """The web side of one run kind (see the module docstring)."""

    name: str
    panels: tuple[str, ...]
    step_fields: tuple[str, ...] | None
    summary_fields: tuple[str, ...] | None
    source_kinds: tuple[str, ...]
    router: APIRouter

    def headline(self, row: RunRow) -> tuple[str, str | None]: ...

    def start(
        self, state: AppState, body: BaseModel, run_id: str
    ) -> tuple[dict[str, Any], Callable[[], RunKind]]: ...

    def resume(self, state: AppState, row: RunRow) -> Callable[[], RunKind]: ...

    def step_response(
        self,
        state: AppState,
        row: RunRow,
        store: RunStore,
        k: int,
        rec: Record,
        particles: bool,
    ) -> bytes: ...

    def particles_table(self, rec: Record) -> tuple[np.ndarray, str]: ...

    def series(self, state: AppState, row: RunRow, store: RunStore | None) -> dict[str, Any]: ...

    def events(self, store: RunStore) -> list[Event]: ...

    def summary(self, k: int, rec: Record) -> dict[str, Any]: ...

    def show(
        self, view: SceneView, state: AppState, row: RunRow, store: RunStore, k: int
    ) -> Shown: ...

    def record(self, state: AppState, row: RunRow, store: RunStore, path: Path) -> int: ...


ADAPTERS: dict[str, KindAdapter] = {a.name: a for a in (visual.ADAPTER, slam.ADAPTER)}


def adapter(kind: str) -> KindAdapter:
    """The adapter of the kind ``kind``."""
    found = ADAPTERS.get(kind)
    if found is None:
        raise HTTPException(422, f"kind: unknown run kind {kind!r}")
    return found


def adapter_of(row: RunRow) -> KindAdapter:
    """The adapter of a run's catalogue row."""
    return adapter(str(row.get("kind") or "visual"))


def feeds(source_kind: str) -> str:
    """The kind of run a source of ``source_kind`` is the input of."""
    for a in ADAPTERS.values():
        if source_kind in a.source_kinds:
            return a.name
    raise ValueError(f"no run kind takes a {source_kind!r} source")


def all_adapters() -> list[KindAdapter]:
    """Every adapter (to register their routers)."""
    return list(ADAPTERS.values())
