"""The dashboard's process state: catalogue, job runner, presenter and read caches.

Caches keep what is costly to open per request: loaded key-frame maps, read-only RunStores
(a reader sees the steps a live job appends) and open frame sources (a lock each: a decoder is
not thread-safe). Folder layout under ``data_dir``::

    catalog.sqlite      the catalogue (app.catalog)
    uploads/            partial uploads (removed on success or failure)
    sources/<id>/       an uploaded video (or image folder) and its track
    maps/<id>/          a key-frame map (vizloc.keyframes)
    runs/<id>/          a run folder (vizloc.runs): store/, exports
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.catalog import Catalog
from app.jobs import JobRunner
from app.settings import Settings
from vizloc.keyframes import KeyframeMap, load_map
from vizloc.runs import STORE_DIR
from vizloc.sources import FrameSource, open_source
from vizloc.store import RunStore

if TYPE_CHECKING:
    from app.scene import Presenter


class AppState:
    """Everything the routes share (one per app)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.data_dir = Path(settings.data_dir).resolve()
        for sub in ("uploads", "sources", "maps", "runs"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)
        self.catalog = Catalog(self.data_dir / "catalog.sqlite")
        self.catalog.mark_interrupted()
        self.runner = JobRunner(self.catalog, settings.max_jobs)
        self.presenter: Presenter | None = None
        self._lock = threading.Lock()
        self._maps: dict[str, KeyframeMap] = {}
        self._stores: dict[str, RunStore] = {}
        self._sources: dict[str, tuple[FrameSource, threading.Lock]] = {}

    # -- paths -----------------------------------------------------------------------------
    def source_dir(self, id_: str) -> Path:
        return self.data_dir / "sources" / id_

    def map_dir(self, id_: str) -> Path:
        return self.data_dir / "maps" / id_

    def run_dir(self, id_: str) -> Path:
        return self.data_dir / "runs" / id_

    # -- runs ------------------------------------------------------------------------------
    def run_info(self, id_: str) -> dict[str, Any] | None:
        """The catalogue row of a run, with the live counters of an active job."""
        row = self.catalog.get_run(id_)
        if row is None:
            return None
        live = self.runner.live(id_)
        if live is not None:
            row.update(live)
            # the job may have finished between the two reads: the catalogue is then final
            if self.runner.live(id_) is None:
                fresh = self.catalog.get_run(id_)
                row = fresh if fresh is not None else row
        return row

    # -- caches ----------------------------------------------------------------------------
    def kmap(self, map_id: str) -> KeyframeMap:
        with self._lock:
            km = self._maps.get(map_id)
            if km is None:
                km = self._maps[map_id] = load_map(self.map_dir(map_id))
            return km

    def store(self, run_id: str) -> RunStore | None:
        """The run's store opened read-only, or None before the job created it."""
        with self._lock:
            st = self._stores.get(run_id)
            if st is None:
                path = self.run_dir(run_id) / STORE_DIR
                if not (path / "meta.json").is_file():  # RunStore.create writes it last
                    return None
                st = self._stores[run_id] = RunStore.open(path)
            return st

    @contextmanager
    def source(self, source_id: str, path: Path) -> Iterator[FrameSource]:
        """An open frame source, used by one request at a time."""
        with self._lock:
            entry = self._sources.get(source_id)
            if entry is None:
                entry = self._sources[source_id] = (open_source(path), threading.Lock())
        with entry[1]:
            yield entry[0]

    def forget_source(self, source_id: str) -> None:
        with self._lock:
            entry = self._sources.pop(source_id, None)
        if entry is not None:
            with entry[1]:
                entry[0].close()

    def close(self) -> None:
        """Stop the jobs and release every cached handle."""
        self.runner.shutdown()
        with self._lock:
            stores = list(self._stores.values())
            sources = list(self._sources.values())
            self._stores.clear()
            self._sources.clear()
            self._maps.clear()
        for st in stores:
            st.close()
        for src, lock in sources:
            with lock:
                src.close()
