"""The SQLite catalogue of sources, maps and runs (stdlib ``sqlite3``).

One file, ``<data_dir>/catalog.sqlite``, four tables. Every write is one transaction; a
connection is opened per operation (cheap, and safe across the job threads). Rows come back as
plain dicts; JSON columns (``*_json``) are decoded into the key without the suffix.

Run rows are also kept in memory once read (:meth:`Catalog.get_run`, :meth:`Catalog.peek_run`):
every step request of a scrubbing client looks its run up, and opening SQLite for it was a
tenth of the request. Every write of a run row through this object drops the cached copy, and
a read that raced a write is not kept (a generation counter), so the cache is exact as long as
this object is the only writer while it is used — the server owns its data folder.

A run is ``kind`` ``visual`` (``map_id`` + ``query_id``, the query drive) or ``slam``
(``query_id`` is the SLAM log source, no map). A source of ``kind`` ``slam`` is a laser log:
``frames`` counts its scans, ``width`` its beams, ``codec`` the log format.

A ``sweep`` (:mod:`app.sweeps`) is a spec (``spec_json``: the checked spec with its cases'
sources and maps by id) and its trials, which are ordinary run rows (``sweep_id``, ``trial``
the trial's id in the spec): the run player and the compare view read them as any run.

Statuses: a map is ``queued | building | done | failed | interrupted``; a run is
``queued | running | paused | done | failed | interrupted | corrupt``; a sweep is
``queued | running | done | cancelled | interrupted``. At start-up
(:mod:`app.recovery`) a job that was computing when the process died becomes ``interrupted``
(its RunStore keeps every step that was completely written; a run resumes from its last
checkpoint) and a run whose folder is damaged ``corrupt``.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypedDict, cast

from vizloc.run.driver import ACTIVE_STATUSES, FINAL_STATUSES

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sources (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, kind TEXT NOT NULL, path TEXT NOT NULL,
    track_path TEXT, frames INTEGER NOT NULL, fps REAL NOT NULL, width INTEGER NOT NULL,
    height INTEGER NOT NULL, duration_s REAL NOT NULL, codec TEXT NOT NULL,
    bytes INTEGER NOT NULL, created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS maps (
    id TEXT PRIMARY KEY, source_id TEXT NOT NULL REFERENCES sources(id), status TEXT NOT NULL,
    path TEXT NOT NULL, frames_read INTEGER NOT NULL DEFAULT 0,
    frames_total INTEGER NOT NULL DEFAULT 0, keyframes INTEGER NOT NULL DEFAULT 0,
    config_json TEXT NOT NULL, error TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS runs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL DEFAULT 'visual', map_id TEXT REFERENCES maps(id),
    query_id TEXT NOT NULL REFERENCES sources(id), status TEXT NOT NULL, path TEXT NOT NULL,
    steps INTEGER NOT NULL DEFAULT 0, total INTEGER NOT NULL DEFAULT 0,
    truth TEXT, seed INTEGER NOT NULL, config_json TEXT NOT NULL, metrics_json TEXT,
    error TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL,
    started_at REAL, finished_at REAL,
    parent_id TEXT REFERENCES runs(id), fork_step INTEGER, name TEXT,
    sweep_id TEXT REFERENCES sweeps(id), trial TEXT
);
CREATE TABLE IF NOT EXISTS sweeps (
    id TEXT PRIMARY KEY, name TEXT, status TEXT NOT NULL, spec_json TEXT NOT NULL,
    total INTEGER NOT NULL, error TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL,
    finished_at REAL
);
"""
# Columns added since (a catalogue without them gets them, empty).
_RUN_COLUMNS_ADDED = (
    "parent_id TEXT REFERENCES runs(id)",
    "fork_step INTEGER",
    "name TEXT",
    "sweep_id TEXT REFERENCES sweeps(id)",
    "trial TEXT",
)
# Catalogues written before SLAM runs: runs had no ``kind`` and a mandatory ``map_id``.
_RUN_COLUMNS_V1 = (
    "id, map_id, query_id, status, path, steps, total, truth, seed, config_json, metrics_json, "
    "error, created_at, updated_at, started_at, finished_at"
)


class SourceRow(TypedDict):
    """A source: a drive (``video`` / ``images``) or a laser log (``slam``)."""

    id: str
    name: str
    kind: str
    path: str
    track_path: str | None
    frames: int  # frames, or a log's scans
    fps: float
    width: int  # pixels, or a log's beams
    height: int
    duration_s: float
    codec: str  # or a log's format
    bytes: int
    created_at: float


class MapRow(TypedDict):
    """A key-frame map built from a source; ``config`` is its MapBuildConfig as a dict."""

    id: str
    source_id: str
    status: str
    path: str
    frames_read: int
    frames_total: int
    keyframes: int
    config: dict[str, Any]
    error: str | None
    created_at: float
    updated_at: float


class RunRow(TypedDict):
    """A run of a kind (:mod:`app.kinds`); ``config`` is its request body, ``metrics`` its
    metrics once finished; ``parent_id`` / ``fork_step`` when it is a fork."""

    id: str
    kind: str
    map_id: str | None
    query_id: str
    status: str
    path: str
    steps: int
    total: int
    truth: str | None
    seed: int
    config: dict[str, Any]
    metrics: dict[str, Any] | None
    error: str | None
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None
    parent_id: str | None
    fork_step: int | None
    name: str | None
    sweep_id: str | None  # a sweep's trial: its sweep and its trial id in the spec
    trial: str | None


ACTIVE_MAP = ("queued", "building")
ACTIVE_SWEEP = ("queued", "running")
ACTIVE_RUN = ACTIVE_STATUSES
FINAL_RUN = FINAL_STATUSES


def new_id(prefix: str) -> str:
    """A short random id such as ``run-3f9a0c1d2b4e``."""
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


def _row(row: sqlite3.Row | dict[str, Any] | None) -> dict[str, Any] | None:
    if row is None:
        return None
    out: dict[str, Any] = {}
    for key in row.keys():
        value = row[key]
        if key.endswith("_json"):
            out[key[: -len("_json")]] = None if value is None else json.loads(value)
        else:
            out[key] = value
    return out


def _encode(fields: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in fields.items():
        if key in ("config", "metrics", "spec"):
            out[f"{key}_json"] = None if value is None else json.dumps(value)
        else:
            out[key] = value
    return out


class ReferenceGone(Exception):
    """A row could not be added: the source or map it refers to was deleted meanwhile
    (a ``DELETE /api/sources/{id}`` racing ``POST /api/maps``); the app answers 409."""


class Catalog:
    """Sources, maps and runs of one data folder."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._runs_lock = threading.Lock()
        self._runs: dict[str, dict[str, Any]] = {}  # run id → raw column values
        self._runs_gen = 0  # bumped by every write of a run row
        with self._tx() as db:
            db.executescript(_SCHEMA)
        self._migrate()

    def _migrate(self) -> None:
        """Bring a catalogue of an older vizloc up to date (one transaction)."""
        with self._tx() as db:
            cols = {r[1] for r in db.execute("PRAGMA table_info(runs)").fetchall()}
            if "kind" in cols:
                for column in _RUN_COLUMNS_ADDED:
                    if column.split()[0] not in cols:
                        db.execute(f"ALTER TABLE runs ADD COLUMN {column}")
                return
            db.execute("ALTER TABLE runs RENAME TO runs_v1")
            start = _SCHEMA.index("CREATE TABLE IF NOT EXISTS runs")
            db.execute(_SCHEMA[start : _SCHEMA.index(");", start) + 1])  # that table only
            db.execute(
                f"INSERT INTO runs ({_RUN_COLUMNS_V1}) SELECT {_RUN_COLUMNS_V1} FROM runs_v1"
            )
            db.execute("DROP TABLE runs_v1")

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=30.0)
        db.row_factory = sqlite3.Row
        db.execute("PRAGMA foreign_keys = ON")
        try:
            with db:  # commit on success, roll back on an exception
                yield db
        finally:
            db.close()

    def _insert(self, table: str, fields: dict[str, Any]) -> dict[str, Any]:
        enc = _encode(fields)
        cols = ", ".join(enc)
        marks = ", ".join("?" for _ in enc)
        try:
            with self._tx() as db:
                db.execute(f"INSERT INTO {table} ({cols}) VALUES ({marks})", tuple(enc.values()))
        except sqlite3.IntegrityError as exc:
            if "FOREIGN KEY" not in str(exc):
                raise
            refs = [f"{k} {fields[k]}" for k in ("source_id", "map_id", "query_id") if k in fields]
            raise ReferenceGone(
                f"{' / '.join(refs)}: deleted while this request was being handled"
            ) from None
        if table == "runs":
            self._forget_runs(fields["id"])
        got = self._get(table, fields["id"])
        assert got is not None
        return got

    def _get(self, table: str, id_: str) -> dict[str, Any] | None:
        with self._tx() as db:
            return _row(db.execute(f"SELECT * FROM {table} WHERE id = ?", (id_,)).fetchone())

    def _list(
        self, table: str, where: str = "", args: tuple[Any, ...] = ()
    ) -> list[dict[str, Any]]:
        with self._tx() as db:
            rows = db.execute(f"SELECT * FROM {table} {where} ORDER BY created_at, id", args)
            return [r for r in map(_row, rows.fetchall()) if r is not None]

    def _update(self, table: str, id_: str, fields: dict[str, Any]) -> None:
        enc = _encode(fields)
        if table != "sources":
            enc["updated_at"] = time.time()
        sets = ", ".join(f"{k} = ?" for k in enc)
        try:
            with self._tx() as db:
                db.execute(f"UPDATE {table} SET {sets} WHERE id = ?", (*enc.values(), id_))
        finally:
            if table == "runs":
                self._forget_runs(id_)

    def _forget_runs(self, id_: str | None = None) -> None:
        """Drop the cached row of run ``id_`` (of every run: None), after a write."""
        with self._runs_lock:
            self._runs_gen += 1
            if id_ is None:
                self._runs.clear()
            else:
                self._runs.pop(id_, None)

    # -- sources ---------------------------------------------------------------------------
    def add_source(self, **fields: Any) -> SourceRow:
        return cast(SourceRow, self._insert("sources", {"created_at": time.time(), **fields}))

    def get_source(self, id_: str) -> SourceRow | None:
        return cast(SourceRow | None, self._get("sources", id_))

    def list_sources(self) -> list[SourceRow]:
        return cast(list[SourceRow], self._list("sources"))

    def source_users(self, id_: str) -> list[str]:
        """Ids of the maps and runs that use source ``id_``."""
        with self._tx() as db:
            maps = db.execute("SELECT id FROM maps WHERE source_id = ?", (id_,)).fetchall()
            runs = db.execute("SELECT id FROM runs WHERE query_id = ?", (id_,)).fetchall()
        return [r[0] for r in maps] + [r[0] for r in runs]

    def update_source(self, id_: str, **fields: Any) -> None:
        self._update("sources", id_, fields)

    def delete_source(self, id_: str) -> list[str]:
        """Delete source ``id_`` unless a map or run uses it: the users then, else ``[]``.

        The check and the delete are one write transaction (``BEGIN IMMEDIATE``), so a map
        or run added at the same moment either comes first (and the delete is refused) or
        finds the source gone (:class:`ReferenceGone`).
        """
        with self._tx() as db:
            db.execute("BEGIN IMMEDIATE")
            maps = db.execute("SELECT id FROM maps WHERE source_id = ?", (id_,)).fetchall()
            runs = db.execute("SELECT id FROM runs WHERE query_id = ?", (id_,)).fetchall()
            users = [r[0] for r in maps] + [r[0] for r in runs]
            if not users:
                db.execute("DELETE FROM sources WHERE id = ?", (id_,))
        return users

    # -- maps ------------------------------------------------------------------------------
    def add_map(self, **fields: Any) -> MapRow:
        now = time.time()
        return cast(MapRow, self._insert("maps", {"created_at": now, "updated_at": now, **fields}))

    def get_map(self, id_: str) -> MapRow | None:
        return cast(MapRow | None, self._get("maps", id_))

    def list_maps(self) -> list[MapRow]:
        return cast(list[MapRow], self._list("maps"))

    def update_map(self, id_: str, **fields: Any) -> None:
        self._update("maps", id_, fields)

    # -- runs ------------------------------------------------------------------------------
    def add_run(self, **fields: Any) -> RunRow:
        now = time.time()
        return cast(RunRow, self._insert("runs", {"created_at": now, "updated_at": now, **fields}))

    def get_run(self, id_: str) -> RunRow | None:
        """The run's row (from memory once read; see the module docstring)."""
        row = self.peek_run(id_)
        if row is not None:
            return row
        with self._runs_lock:
            gen = self._runs_gen
        with self._tx() as db:
            found = db.execute("SELECT * FROM runs WHERE id = ?", (id_,)).fetchone()
        if found is None:
            return None
        raw = {key: found[key] for key in found.keys()}
        with self._runs_lock:
            if self._runs_gen == gen:  # no write since the read began: the row is current
                self._runs[id_] = raw
        return cast(RunRow, _row(raw))

    def peek_run(self, id_: str) -> RunRow | None:
        """The run's row if it is in memory, else None (never touches the database)."""
        with self._runs_lock:
            raw = self._runs.get(id_)
        return cast(RunRow | None, _row(raw))

    def list_runs(self) -> list[RunRow]:
        return cast(list[RunRow], self._list("runs"))

    def update_run(self, id_: str, **fields: Any) -> None:
        self._update("runs", id_, fields)

    def claim_run(self, id_: str, from_status: str, **fields: Any) -> bool:
        """Update run ``id_`` only if its status is ``from_status`` (one transaction).

        True when it was: two requests racing to resume a run cannot both start it.
        """
        enc = _encode(fields)
        enc["updated_at"] = time.time()
        sets = ", ".join(f"{k} = ?" for k in enc)
        try:
            with self._tx() as db:
                cur = db.execute(
                    f"UPDATE runs SET {sets} WHERE id = ? AND status = ?",
                    (*enc.values(), id_, from_status),
                )
                return cur.rowcount == 1
        finally:
            self._forget_runs(id_)

    def sweep_runs(self, sweep_id: str) -> list[dict[str, Any]]:
        """The runs (trials) of sweep ``sweep_id``, in the spec's order (as they were added)."""
        with self._tx() as db:
            rows = db.execute("SELECT * FROM runs WHERE sweep_id = ? ORDER BY rowid", (sweep_id,))
            return [r for r in map(_row, rows.fetchall()) if r is not None]

    # -- sweeps ----------------------------------------------------------------------------
    def add_sweep(self, runs: list[dict[str, Any]], **fields: Any) -> dict[str, Any]:
        """A sweep and the rows of its trials (``runs``), in one transaction."""
        now = time.time()
        sweep = _encode({"created_at": now, "updated_at": now, **fields})
        rows = [_encode({"created_at": now, "updated_at": now, **r}) for r in runs]
        with self._tx() as db:
            db.execute(
                f"INSERT INTO sweeps ({', '.join(sweep)}) VALUES ({', '.join('?' * len(sweep))})",
                tuple(sweep.values()),
            )
            for r in rows:
                cols, marks = ", ".join(r), ", ".join("?" * len(r))
                db.execute(f"INSERT INTO runs ({cols}) VALUES ({marks})", tuple(r.values()))
        self._forget_runs()
        got = self._get("sweeps", fields["id"])
        assert got is not None
        return got

    def get_sweep(self, id_: str) -> dict[str, Any] | None:
        return self._get("sweeps", id_)

    def list_sweeps(self) -> list[dict[str, Any]]:
        return self._list("sweeps")

    def update_sweep(self, id_: str, **fields: Any) -> None:
        self._update("sweeps", id_, fields)

    # -- start-up --------------------------------------------------------------------------
    def mark_interrupted(self) -> int:
        """Jobs left active by a previous process become ``interrupted``; returns how many."""
        now = time.time()
        with self._tx() as db:
            a = db.execute(  # an unfinished build has no map folder: no key frames either
                "UPDATE maps SET status = 'interrupted', keyframes = 0, updated_at = ? "
                "WHERE status IN (?, ?)",
                (now, *ACTIVE_MAP),
            ).rowcount
            b = db.execute(
                "UPDATE runs SET status = 'interrupted', updated_at = ? WHERE status IN (?, ?, ?)",
                (now, *ACTIVE_RUN),
            ).rowcount
            c = db.execute(
                "UPDATE sweeps SET status = 'interrupted', updated_at = ? WHERE status IN (?, ?)",
                (now, *ACTIVE_SWEEP),
            ).rowcount
        self._forget_runs()
        return int(a) + int(b) + int(c)
