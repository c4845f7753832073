"""The dashboard's process state: catalogue, job runner, presenter and read caches.

Caches keep what is costly to open per request: loaded key-frame maps, read-only RunStores
(a reader sees the steps a live job appends) and open frame sources (a lock each: a decoder is
not thread-safe). Each is a bounded LRU (:data:`MAX_OPEN_STORES`, :data:`MAX_MAPS`,
:data:`MAX_SOURCES`): a store holds two file descriptors, a source its decoder's, and 500
runs read once each would otherwise keep 1,000 descriptors open (EMFILE under
``ulimit -n 200`` after about 90 runs, then every route failed until a restart). An evicted
store is not closed under a request still reading it: it is a :class:`_SharedStore`, closed
when the last reference goes (at once in CPython). Folder layout under ``data_dir``::

    catalog.sqlite      the catalogue (app.catalog)
    uploads/            partial uploads (removed on success or failure)
    sources/<id>/       an uploaded video (or image folder) and its track
    maps/<id>/          a key-frame map (vizloc.route.keyframes)
    runs/<id>/          a run folder (vizloc.route.run): store/, exports
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.catalog import ACTIVE_RUN, FINAL_RUN, Catalog, RunRow
from app.image_cache import ImageCache
from app.jobs import JobRunner
from app.recovery import Recovery, mark_corrupt, recover
from app.settings import Settings
from vizloc.errors import VizlocError
from vizloc.io.sources import FrameSource, open_source
from vizloc.route.keyframes import KeyframeMap, load_map
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import RunStore, StoreCorrupt

if TYPE_CHECKING:
    from app.scene_views import Presenter


MAX_OPEN_STORES = 64  # read-only run stores kept open (2 descriptors each)
MAX_MAPS = 8  # loaded key-frame maps kept in memory
MAX_SOURCES = 16  # frame sources kept open (a decoder each)


class _SharedStore(RunStore):
    """A read-only store the requests share: the cache may evict it while a request (a live
    socket, a long export) still reads it, so it closes itself when the last one is done."""

    def __del__(self) -> None:
        self.close()


class CorruptRun(VizlocError):
    """A run whose folder is damaged: reported (HTTP 409 with the reason), never served."""

    def __init__(self, run_id: str, reason: str) -> None:
        self.run_id = run_id
        self.reason = reason
        super().__init__(f"run {run_id} is corrupt: {reason}")


class AppState:
    """Everything the routes share (one per app)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.data_dir = Path(settings.data_dir).resolve()
        for sub in ("uploads", "sources", "maps", "runs"):
            (self.data_dir / sub).mkdir(parents=True, exist_ok=True)
        self.catalog = Catalog(self.data_dir / "catalog.sqlite")
        self.recovery: Recovery = recover(self.data_dir, self.catalog)  # after a crash
        self.runner = JobRunner(self.catalog, settings.max_jobs)
        self.presenter: Presenter | None = None
        self._lock = threading.Lock()
        self._maps: OrderedDict[str, KeyframeMap] = OrderedDict()
        self._stores: OrderedDict[str, RunStore] = OrderedDict()
        self._sources: OrderedDict[str, tuple[FrameSource, threading.Lock]] = OrderedDict()
        self.images = ImageCache()  # encoded grid images of SLAM steps

    # -- paths -----------------------------------------------------------------------------
    def source_dir(self, id_: str) -> Path:
        return self.data_dir / "sources" / id_

    def map_dir(self, id_: str) -> Path:
        return self.data_dir / "maps" / id_

    def run_dir(self, id_: str) -> Path:
        return self.data_dir / "runs" / id_

    # -- runs ------------------------------------------------------------------------------
    def run_info(self, id_: str) -> RunRow | None:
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

    def final_run_row(self, id_: str) -> RunRow | None:
        """The row of a run in a final status if the catalogue has it in memory, else None.

        Never blocks (no database, no job lock): the step routes call it on the event loop.
        No job computes a run whose catalogue status is final (a resume first sets it back to
        ``queued``), so the row needs no live counters.
        """
        row = self.catalog.peek_run(id_)
        return row if row is not None and row["status"] in FINAL_RUN else None

    # -- caches ----------------------------------------------------------------------------
    def kmap(self, map_id: str) -> KeyframeMap:
        with self._lock:
            km = self._maps.get(map_id)
            if km is None:
                km = self._maps[map_id] = load_map(self.map_dir(map_id))
                while len(self._maps) > MAX_MAPS:
                    self._maps.popitem(last=False)
            else:
                self._maps.move_to_end(map_id)
            return km

    def open_counts(self) -> dict[str, int]:
        """How many stores, maps and sources the caches hold now."""
        with self._lock:
            return {
                "stores": len(self._stores),
                "maps": len(self._maps),
                "sources": len(self._sources),
            }

    def store(self, run_id: str) -> RunStore | None:
        """The run's store opened read-only, or None before the job created it.

        A store opened here for the first time is checked (:meth:`RunStore.check`); a damaged
        one marks the run ``corrupt`` and raises :class:`CorruptRun`.
        """
        with self._lock:
            st = self._stores.get(run_id)
            if st is not None:
                self._stores.move_to_end(run_id)
        if st is not None:
            return st
        row = self.catalog.get_run(run_id)
        if row is not None and row["status"] == "corrupt":
            raise CorruptRun(run_id, row["error"] or "the run folder is damaged")
        path = self.run_dir(run_id) / STORE_DIR
        if not (path / "meta.json").is_file():  # RunStore.create writes it last
            return None
        try:
            st = _SharedStore.open(path)
        except StoreCorrupt as exc:
            raise self.corrupt(run_id, exc) from None
        try:
            if row is not None and row["status"] not in ACTIVE_RUN:
                st.check(expected_steps=row["steps"], finished=row["status"] == "done")
        except StoreCorrupt as exc:
            st.close()
            raise self.corrupt(run_id, exc) from None
        with self._lock:
            other = self._stores.setdefault(run_id, st)
            while len(self._stores) > MAX_OPEN_STORES:
                self._stores.popitem(last=False)  # closed once no request holds it
        if other is not st:  # another request opened it meanwhile
            st.close()
        return other

    def read_step(
        self, run_id: str, store: RunStore, k: int, fields: tuple[str, ...] | None = None
    ) -> dict[str, Any]:
        """Step ``k`` of a run's store; a record whose checksum is wrong marks the run
        corrupt and raises :class:`CorruptRun` (HTTP 409)."""
        try:
            return store.read(k, fields)
        except StoreCorrupt as exc:
            raise self.corrupt(run_id, exc) from None

    def corrupt(self, run_id: str, exc: StoreCorrupt) -> CorruptRun:
        """Record a damaged store found while serving; the error to raise (HTTP 409)."""
        reason = f"{Path(exc.path).name}: {exc.reason}"
        mark_corrupt(self.catalog, run_id, reason)
        self.forget_store(run_id)
        return CorruptRun(run_id, f"the run folder is damaged: {reason}")

    def forget_store(self, run_id: str) -> None:
        """Drop the cached reader of a run (its store was cut back or found damaged)."""
        with self._lock:
            st = self._stores.pop(run_id, None)
        self.images.drop_run(run_id)
        if st is not None:
            st.close()

    @contextmanager
    def source(self, source_id: str, path: Path) -> Iterator[FrameSource]:
        """An open frame source, used by one request at a time."""
        evicted = []
        with self._lock:
            entry = self._sources.get(source_id)
            if entry is None:
                entry = self._sources[source_id] = (open_source(path), threading.Lock())
                while len(self._sources) > MAX_SOURCES:
                    evicted.append(self._sources.popitem(last=False)[1])
            else:
                self._sources.move_to_end(source_id)
        for src, lock in evicted:  # after the request using it (a closed source reopens)
            with lock:
                src.close()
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
