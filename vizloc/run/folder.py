"""A command-line run folder: computed under a partial name, locked, renamed when complete.

``vizloc localize … -o runs/r1`` (and ``vizloc slam``) computes in a *partial folder* beside
the run folder it was asked for (``runs/.r1.partial`` for ``-o runs/r1``) through the run
driver (:mod:`vizloc.run.driver`), writes the kind's exports there and renames it when the run
is complete. A run killed on the way keeps that folder with its store and last checkpoint;
``vizloc resume runs/r1`` (:mod:`vizloc.run.resume`) goes on from there.

The partial folder is locked (``flock`` on the folder itself) while a process computes in it,
so a second ``vizloc resume`` of a run that is still computing is refused; the kernel drops
the lock when the process dies, however it dies.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vizloc.errors import VizlocError
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.child_iter import WorkerKilled
from vizloc.run.driver import CheckpointPolicy, RunInterrupted, drive, finish
from vizloc.run.kinds import Record, RunKind
from vizloc.run.store import RunStore

PARTIAL_SUFFIX = ".partial"
STORE_DIR = "store"


def partial_dir(run_dir: str | Path) -> Path:
    """The folder a run is computed in before it is renamed to ``run_dir``."""
    out = Path(run_dir)
    return out.with_name(f".{out.name}{PARTIAL_SUFFIX}")


def run_dir_of(partial: Path) -> Path | None:
    """The run folder a partial folder becomes, or None when ``partial`` is not named like one."""
    name = partial.name
    if (
        name.startswith(".")
        and name.endswith(PARTIAL_SUFFIX)
        and len(name) > 1 + len(PARTIAL_SUFFIX)
    ):
        return partial.with_name(name[1 : -len(PARTIAL_SUFFIX)])
    return None


class FolderLock:
    """An exclusive ``flock`` on a folder, held until :meth:`release` (or the process ends)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._fd = os.open(folder, os.O_RDONLY)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            raise VizlocError(
                f"{folder}: the run is being computed by another process right now"
            ) from None

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = -1


def remove_partial(run_dir: str | Path, wait_s: float = 10.0) -> None:
    """Remove ``run_dir``'s partial folder once no process computes in it (its lock is free),
    waiting up to ``wait_s`` for one that is ending (a cancelled worker)."""
    partial = partial_dir(run_dir)
    deadline = time.monotonic() + wait_s
    while partial.exists():
        try:
            lock = FolderLock(partial)
        except FileNotFoundError:
            return  # removed meanwhile
        except VizlocError:  # locked: its process is still there
            if time.monotonic() >= deadline:
                break
            time.sleep(0.05)
            continue
        try:
            shutil.rmtree(partial, ignore_errors=True)
        finally:
            lock.release()
        return
    shutil.rmtree(partial, ignore_errors=True)


def run_in_folder(
    kind: RunKind,
    out_dir: str | Path,
    policy: CheckpointPolicy | None = None,
    on_step: Callable[[Record], None] | None = None,
) -> dict[str, Any]:
    """Compute the run ``kind`` into the folder ``out_dir`` atomically; its metrics.

    A Ctrl-C checkpoints where it stopped and raises :class:`RunInterrupted` (the partial
    folder stays, for ``vizloc resume``); any other error removes the partial folder.
    """
    out = Path(out_dir)
    partial = partial_dir(out)
    if out.exists():
        raise VizlocError(f"{out}: run folder already exists")
    if partial.exists():
        raise VizlocError(
            f"{out}: an interrupted run of it is in {partial}: `vizloc resume {out}` goes on "
            "with it (or remove that folder to start again)"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    partial.mkdir()
    lock = FolderLock(partial)
    try:
        with RunStore.create(partial / STORE_DIR, kind.meta()) as store:
            return complete(kind, store, kind.initial(), partial, out, policy, on_step)
    except (RunInterrupted, WorkerKilled):
        raise  # the partial folder stays with its last checkpoint, for `vizloc resume`
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        lock.release()


def complete(
    kind: RunKind,
    store: RunStore,
    start: Checkpoint,
    partial: Path,
    out: Path,
    policy: CheckpointPolicy | None,
    on_step: Callable[[Record], None] | None,
) -> dict[str, Any]:
    """The steps from ``start`` on, the exports, and the rename of ``partial`` to ``out``."""
    result = drive(kind, store, start, policy or CheckpointPolicy(), on_step=on_step, run_dir=out)
    try:
        metrics = finish(kind, partial, store, result)
    except KeyboardInterrupt:
        raise RunInterrupted(out, len(store)) from None  # every step is in: resume exports
    if metrics is None:
        raise VizlocError(f"{out}: the run has no steps")
    partial.rename(out)
    return metrics
