"""Sweeps in the dashboard's background: the trials of a planned sweep on the sweep engine.

A sweep (:mod:`app.sweep_plan`) is catalogued with a run row per trial (``queued``). Its thread
waits for the maps it queued, then hands the trials to :func:`vizloc.sweep.engine.trial_events`
in a child process (:mod:`vizloc.run.child_iter`: Ray's start forks helper processes, which a
threaded server process must not do, and the server keeps no Ray state): Ray on this machine,
or the cluster at ``VIZLOC_SWEEP_ADDRESS``, with at most ``VIZLOC_SWEEP_WORKERS`` trials
computing at once (default 1), and one sweep computing at a time (the others stay
``queued``), so a sweep takes a bounded share of the machine beside the dashboard's own jobs
(``VIZLOC_MAX_JOBS``). Each trial makes its run folder ``runs/<run id>/`` with the same code
as ``vizloc sweep`` and ``vizloc localize`` (a Ray worker process writes it); as it is handed
to Ray its row becomes ``running``, as it ends ``done`` (steps, metrics, and its worst step —
its largest error while it said it was localized — where the run player opens it) or
``failed`` with the trial's error.

Cancelling stops the sweep: the trials in flight are killed (their partial folders removed),
the ones not started and those become ``interrupted`` ("the sweep was cancelled"), the sweep
``cancelled``. A server stopped during a sweep (or killed: start-up recovery) leaves it
``interrupted``; its finished trials stay as they are.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from app.state import AppState
from app.sweep_plan import PlannedTrial, task_case
from vizloc.run.child_iter import iterate_in_child
from vizloc.run.folder import STORE_DIR, remove_partial
from vizloc.run.kinds import track_of
from vizloc.run.store import RunStore
from vizloc.sweep.engine import CANCEL_WAIT_S
from vizloc.sweep.spec import SweepSpec
from vizloc.sweep.trial import TrialTask

log = logging.getLogger(__name__)

_MAP_FINAL = ("done", "failed", "interrupted")
CANCELLED = "the sweep was cancelled"


def worst_step(store: RunStore) -> int | None:
    """The stored step where the run was most wrong: the largest error among the steps where
    it said it was localized (confidently wrong), else the largest of all (None without a
    truth). The start of a run from a uniform prior is wrong by design, and not the point."""
    track = track_of(store)
    err = np.abs(track.error)
    sure = np.where(track.localized, err, np.nan)
    for values in (sure, err):
        if np.isfinite(values).any():
            return int(np.nanargmax(values))
    return None


def scalar_metrics(metrics: dict[str, Any] | None) -> dict[str, float]:
    """The finite numbers of a run's metrics (what a heatmap can show), by name."""
    out = {}
    for key, value in (metrics or {}).items():
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            out[key] = float(value)
    return out


class SweepRunner:
    """The dashboard's sweeps: one thread each, one computing at a time."""

    def __init__(self, state: AppState) -> None:
        self.state = state
        self._turn = threading.Lock()  # held by the sweep computing now
        self._lock = threading.Lock()
        self._cancel: dict[str, threading.Event] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._closing = False  # the server stops: a sweep stopped now is interrupted

    def submit(
        self, sweep_id: str, spec: SweepSpec, trials: list[PlannedTrial], maps: list[str]
    ) -> None:
        stop = threading.Event()
        thread = threading.Thread(
            target=self._run, args=(sweep_id, spec, trials, maps, stop),
            name=f"vizloc-{sweep_id}", daemon=True,
        )  # fmt: skip
        with self._lock:
            self._cancel[sweep_id] = stop
            self._threads[sweep_id] = thread
        thread.start()

    def active(self, sweep_id: str) -> bool:
        with self._lock:
            t = self._threads.get(sweep_id)
        return t is not None and t.is_alive()

    def cancel(self, sweep_id: str) -> bool:
        """Ask a sweep to stop; True if it was active here."""
        with self._lock:
            stop = self._cancel.get(sweep_id)
        if stop is None or not self.active(sweep_id):
            return False
        stop.set()
        return True

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Cancel every sweep and wait for their threads."""
        with self._lock:
            self._closing = True
            stops, threads = list(self._cancel.values()), list(self._threads.values())
        for stop in stops:
            stop.set()
        for t in threads:
            t.join(timeout_s)

    # -- the sweep's thread ----------------------------------------------------------------
    def _run(
        self,
        sweep_id: str,
        spec: SweepSpec,
        trials: list[PlannedTrial],
        maps: list[str],
        stop: threading.Event,
    ) -> None:
        cat = self.state.catalog
        with self._turn:
            fields: dict[str, Any] = {"status": "done"}
            try:
                if stop.is_set():
                    raise _Cancelled
                cat.update_sweep(sweep_id, status="running")
                failed_maps = self._wait_maps(maps, stop)
                tasks = []
                for p in trials:
                    if p.map_id in failed_maps:
                        cat.update_run(
                            p.run_id, status="failed", finished_at=time.time(),
                            error=f"map {p.map_id}: {failed_maps[p.map_id]}",
                        )  # fmt: skip
                        continue
                    case = task_case(self.state, p.trial.case, p)
                    folder = str(self.state.run_dir(p.run_id))
                    tasks.append(
                        TrialTask(p.run_id, case, spec.base, p.trial.params, p.trial.seed, folder)
                    )
                self._compute(tasks, stop)
            except _Cancelled:
                pass
            except Exception as exc:  # Ray cannot start, the cluster went away: the sweep's end
                log.exception("sweep %s failed", sweep_id)
                fields = {"status": "failed", "error": str(exc)}
            finally:
                if stop.is_set():
                    fields = {"status": self._stopped()}
                why = "the server stopped" if self._closing else CANCELLED
                self._close_trials(trials, why if stop.is_set() else "the sweep failed")
                # last: a client that sees the sweep's end sees every trial's
                cat.update_sweep(sweep_id, finished_at=time.time(), **fields)

    def _stopped(self) -> str:
        return "interrupted" if self._closing else "cancelled"

    def _wait_maps(self, maps: list[str], stop: threading.Event) -> dict[str, str]:
        """Wait for the sweep's map builds; the failed ones with their error."""
        failed: dict[str, str] = {}
        for mid in maps:
            while True:
                row = self.state.catalog.get_map(mid)
                if row is None or row["status"] in _MAP_FINAL:
                    break
                if stop.wait(0.2):
                    self.state.runner.cancel(mid)
                    raise _Cancelled
            if row is None or row["status"] != "done":
                failed[mid] = "deleted" if row is None else f"{row['status']}: {row['error']}"
        return failed

    def _compute(self, tasks: list[TrialTask], stop: threading.Event) -> None:
        """The trials on the sweep engine, driven from a child process (Ray is started or
        joined there: its start forks helpers, which a threaded server must not do)."""
        cat = self.state.catalog
        settings = self.state.settings
        events = iterate_in_child(
            "vizloc.sweep.engine:trial_events", tasks, settings.sweep_address,
            settings.sweep_workers, grace_s=CANCEL_WAIT_S + 5,
        )  # fmt: skip
        try:
            for kind, value in events:
                if kind == "submitted":
                    cat.update_run(value, status="running", started_at=time.time())
                elif kind == "finished":
                    self._finished(value)
                if stop.is_set():
                    break  # closing the events kills the child, its Ray and the trials
        finally:
            events.close()

    def _finished(self, result: dict[str, Any]) -> None:
        cat, rid = self.state.catalog, result["id"]
        if result["status"] != "ok":
            cat.update_run(rid, status="failed", error=result["error"], finished_at=time.time())
            return
        with RunStore.open(self.state.run_dir(rid) / STORE_DIR) as store:
            steps, worst = len(store), worst_step(store)
        row = cat.get_run(rid)
        assert row is not None
        cat.update_run(
            rid, status="done", steps=steps, total=steps, metrics=result["metrics"],
            config={**row["config"], "worst_step": worst}, finished_at=time.time(),
        )  # fmt: skip

    def _close_trials(self, trials: list[PlannedTrial], why: str) -> None:
        """Trials left queued or running when the sweep ends: ``interrupted``, no partial
        folder left behind (a killed worker's)."""
        for p in trials:
            row = self.state.catalog.get_run(p.run_id)
            if row is not None and row["status"] in ("queued", "running"):
                remove_partial(self.state.run_dir(p.run_id))
                self.state.catalog.update_run(
                    p.run_id, status="interrupted", error=why, finished_at=time.time()
                )


class _Cancelled(Exception):
    """The sweep was cancelled before its trials were handed to Ray."""
