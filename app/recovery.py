"""Start-up recovery of a data folder after a crash (``kill -9``, a power cut, an OOM kill).

:func:`recover` runs once when the dashboard opens its data folder, before any job starts:

* ``uploads/*``: partial uploads (a request that never finished) are removed.
* ``maps/.<id>.building-*`` and ``runs/.<id>.running-*``: the temporary folders of builds that
  never finished are removed, and so are ``runs/.<id>.partial`` (a sweep trial's run folder
  before its rename; the server's own sweeps are not resumed, and a sweep left ``queued`` or
  ``running`` becomes ``interrupted``). A map left ``queued``/``building`` whose folder is complete and
  loads (the rename happened, the catalogue write did not) becomes ``done``; otherwise any
  folder is removed and it is ``interrupted``. A ``done`` map whose folder is gone or does not
  load becomes ``failed`` with the reason.
* ``sources/<id>/`` without a catalogue row (a crash between the move and the insert, or in
  the middle of a delete) is removed; a row whose file is gone is removed when nothing uses
  it, otherwise kept with a warning in the log.
* Runs left ``queued``/``running``/``paused`` become ``interrupted`` (they can be resumed from
  their last checkpoint); each run's store is checked (:meth:`vizloc.run.store.RunStore.check`)
  and a damaged one is ``corrupt`` with the reason, so it is never served as if it were fine.
  An interrupted run's ``steps`` becomes what its store really holds.
* Temporary files of atomic writes (``.*.tmp*``) left in run folders, and half-uploaded tracks
  (``sources/<id>/.track-upload.*``), are removed.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from app.catalog import ACTIVE_MAP, ACTIVE_RUN, ACTIVE_SWEEP, Catalog, RunRow
from vizloc.errors import VizlocError
from vizloc.route.keyframes import load_map
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import META_NAME, RunStore, StoreCorrupt

log = logging.getLogger(__name__)


@dataclass
class Recovery:
    """What :func:`recover` found and did (also logged)."""

    removed: list[str] = field(default_factory=list)  # paths relative to the data folder
    maps: dict[str, str] = field(default_factory=dict)  # map id -> new status
    runs: dict[str, str] = field(default_factory=dict)  # run id -> new status
    dropped_sources: list[str] = field(default_factory=list)


def _remove(path: Path, data_dir: Path, rec: Recovery) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)
    rec.removed.append(str(path.relative_to(data_dir)))


def recover(data_dir: Path, catalog: Catalog) -> Recovery:
    """Make the data folder and the catalogue agree again (see the module docstring)."""
    rec = Recovery()
    for p in sorted((data_dir / "uploads").iterdir()):
        _remove(p, data_dir, rec)
    for sub, marker in (("maps", ".building-"), ("runs", ".running-"), ("runs", ".partial")):
        for p in sorted((data_dir / sub).iterdir()):
            if p.name.startswith(".") and marker in p.name:
                _remove(p, data_dir, rec)
    for sweep in catalog.list_sweeps():
        if sweep["status"] in ACTIVE_SWEEP:
            catalog.update_sweep(sweep["id"], status="interrupted")
    _recover_sources(data_dir, catalog, rec)
    _recover_maps(data_dir, catalog, rec)
    _recover_runs(data_dir, catalog, rec)
    if rec.removed or rec.maps or rec.runs or rec.dropped_sources:
        log.warning(
            "recovered %s: removed %s; maps %s; runs %s; dropped sources %s",
            data_dir,
            rec.removed,
            rec.maps,
            rec.runs,
            rec.dropped_sources,
        )
    return rec


def _recover_sources(data_dir: Path, catalog: Catalog, rec: Recovery) -> None:
    rows = {r["id"]: r for r in catalog.list_sources()}
    for p in sorted((data_dir / "sources").iterdir()):
        if p.name not in rows:
            _remove(p, data_dir, rec)
    for sid, row in rows.items():
        for tmp in sorted((data_dir / "sources" / sid).glob(".track-upload*")):
            _remove(tmp, data_dir, rec)  # a track upload that never finished
        if Path(row["path"]).exists():
            continue
        if catalog.source_users(sid):
            log.warning("source %s: its file %s is missing (kept: in use)", sid, row["path"])
            continue
        catalog.delete_source(sid)
        shutil.rmtree(data_dir / "sources" / sid, ignore_errors=True)
        rec.dropped_sources.append(sid)


def _recover_maps(data_dir: Path, catalog: Catalog, rec: Recovery) -> None:
    for row in catalog.list_maps():
        folder = data_dir / "maps" / row["id"]
        if row["status"] in ACTIVE_MAP:
            try:
                kmap = load_map(folder)
            except VizlocError:
                if folder.exists():
                    _remove(folder, data_dir, rec)
                catalog.update_map(
                    row["id"], status="interrupted", error="the server stopped during the build"
                )
                rec.maps[row["id"]] = "interrupted"
            else:  # renamed into place, the catalogue write was lost: the map is complete
                catalog.update_map(row["id"], status="done", keyframes=kmap.size, error=None)
                rec.maps[row["id"]] = "done"
        elif row["status"] == "done" and not (folder / "map.json").is_file():
            catalog.update_map(row["id"], status="failed", error="the map folder is missing")
            rec.maps[row["id"]] = "failed"


def _recover_runs(data_dir: Path, catalog: Catalog, rec: Recovery) -> None:
    for row in catalog.list_runs():
        was = row["status"]
        if was in ACTIVE_RUN:
            catalog.update_run(row["id"], status="interrupted")
            rec.runs[row["id"]] = "interrupted"
            row["status"] = "interrupted"
        store_dir = data_dir / "runs" / row["id"] / STORE_DIR
        for folder in (store_dir.parent, store_dir):
            for tmp in sorted(folder.glob(".*.tmp*")) if folder.is_dir() else ():
                _remove(tmp, data_dir, rec)
        if row["status"] not in ("interrupted", "done"):
            continue
        if not (store_dir / META_NAME).is_file():
            if row["status"] == "done" or row["steps"] > 0:
                mark_corrupt(catalog, row["id"], "the run store is missing")
                rec.runs[row["id"]] = "corrupt"
            continue
        problem, steps = check_store(store_dir, row)
        if problem is not None:
            mark_corrupt(catalog, row["id"], problem)
            rec.runs[row["id"]] = "corrupt"
        elif row["status"] == "interrupted" and steps != row["steps"]:
            catalog.update_run(row["id"], steps=steps)


def check_store(store_dir: Path, row: RunRow) -> tuple[str | None, int]:
    """``(reason, steps)``: why the run's store is damaged (None when it is fine)."""
    try:
        with RunStore.open(store_dir) as store:
            store.check(expected_steps=row["steps"], finished=row["status"] == "done")
            return None, len(store)
    except StoreCorrupt as exc:
        return f"{Path(exc.path).name}: {exc.reason}", 0
    except VizlocError as exc:  # meta.json unreadable, a file missing
        reason = getattr(exc, "reason", str(exc))
        name = Path(getattr(exc, "path", store_dir)).name
        return f"{name}: {reason}", 0
    except OSError as exc:
        return f"cannot read the run store: {exc.strerror}", 0


def mark_corrupt(catalog: Catalog, run_id: str, reason: str) -> None:
    """Record that a run's folder is damaged: status ``corrupt``, ``error`` the reason."""
    log.error("run %s is corrupt: %s", run_id, reason)
    catalog.update_run(run_id, status="corrupt", error=f"the run folder is damaged: {reason}")
