"""Resuming an interrupted run of any kind (``vizloc resume RUN_DIR``, dashboard resume).

``vizloc localize … -o runs/r1`` and ``vizloc slam … -o runs/r1`` compute in
``runs/.r1.partial`` (:mod:`vizloc.run.folder`). When the run is killed (``kill -9``, a power
cut, a Ctrl-C) that folder stays, with the run's store and its last checkpoint.
:func:`resume_in_folder` finds it from ``runs/r1`` (or is given it), rebuilds the run from the
store's metadata (its kind's ``from_meta``: configuration, seed and the absolute ``inputs``),
cuts the store back to the checkpoint (:func:`open_for_resume`), computes the remaining steps
and renames the folder to ``runs/r1``. The steps equal those of an uninterrupted run, byte for
byte.

Before anything is written the whole store is checked read-only (every record's checksum and
step number, the index, the metadata) and the checkpoint is matched to the configuration, so a
refusal (not a run folder, a finished run, a run computing elsewhere, a damaged store, another
configuration) changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from vizloc.errors import InputError, VizlocError
from vizloc.run.checkpoint import Checkpoint, CheckpointMismatch, load_checkpoint
from vizloc.run.driver import CheckpointPolicy
from vizloc.run.folder import STORE_DIR, FolderLock, complete, partial_dir, run_dir_of
from vizloc.run.fork import fork_floor
from vizloc.run.kinds import Record, RunKind, from_meta
from vizloc.run.store import META_NAME, RunStore, StoreCorrupt


class CannotResume(VizlocError):
    """A run folder that cannot be resumed; the message names it and says why."""

    def __init__(self, run_dir: Path, reason: str) -> None:
        self.run_dir = run_dir
        super().__init__(f"cannot resume {run_dir}: {reason}")


def find_interrupted(run_dir: str | Path) -> tuple[Path, Path]:
    """``(partial folder, run folder)`` of an interrupted run named by either of the two.

    Raises :class:`CannotResume` when there is nothing to resume there.
    """
    given = Path(run_dir)
    out = run_dir_of(given)
    if out is not None:
        partial = given
    else:
        out, partial = given, partial_dir(given)
    if partial.is_dir():
        return partial, out
    if not out.exists():
        raise CannotResume(
            given, f"no such run folder, and no interrupted run ({partial.name}) beside it"
        )
    store = out / STORE_DIR
    if not out.is_dir() or not (store / META_NAME).is_file():
        raise CannotResume(given, "not a vizloc run folder (it holds no store/meta.json)")
    try:
        with RunStore.open(store) as st:
            status = st.meta.get("status")
    except InputError as exc:
        raise CannotResume(given, str(exc)) from None
    if status == "done":
        raise CannotResume(given, "the run is finished (status done): nothing to resume")
    raise CannotResume(
        given,
        f"a run folder with status {status!r} but no interrupted run ({partial.name}) beside it; "
        "a dashboard run resumes with POST /api/runs/{id}/resume",
    )


def verify_store(store_dir: Path) -> dict[str, Any]:
    """Read-only check of a whole store (index, every record's checksum and step number);
    its metadata. Raises :class:`~vizloc.run.store.StoreCorrupt` / InputError with the reason."""
    if not store_dir.is_dir():
        raise InputError(store_dir, "not a run store (the folder is missing)")
    with RunStore.open(store_dir) as st:
        st.check()
        for k in range(len(st)):
            got = st.read(k, fields=()).get("step")
            if got != k:
                raise StoreCorrupt(store_dir, f"step {k} is stored as {got!r}")
        return st.meta


def open_for_resume(
    store_dir: str | Path, kind: RunKind, truncate: bool = True
) -> tuple[RunStore, Checkpoint, str]:
    """Open an interrupted run's store for appending, at its last checkpoint.

    Returns ``(store, checkpoint, why)``. The store is cut back to the checkpoint's steps (the
    steps after it are computed again, and come out the same). Without a usable checkpoint
    (none yet, a damaged one, or one ahead of what the store kept) the run starts again from
    step 0, which is exact too; ``why`` says which. A checkpoint made with another
    configuration or seed is refused (:class:`~vizloc.run.checkpoint.CheckpointMismatch`). With
    ``truncate=False`` the caller cuts the store (``store.truncate(checkpoint.steps)``) itself,
    e.g. after recording the new step count elsewhere.
    """
    store = RunStore.open(store_dir, writable=True)
    try:
        why = "checkpoint"
        ckpt: Checkpoint | None
        try:
            ckpt = load_checkpoint(store.path, kind.state_types, kind.fingerprint())
        except CheckpointMismatch:
            raise
        except InputError as exc:
            ckpt, why = None, f"damaged checkpoint ({exc.reason}): from step 0"
        if ckpt is None:
            why = why if why != "checkpoint" else "no checkpoint: from step 0"
            ckpt = kind.initial()
        elif ckpt.steps > len(store):
            why = (
                f"checkpoint at step {ckpt.steps} is ahead of the {len(store)} stored: from step 0"
            )
            ckpt = kind.initial()
        if ckpt.steps < fork_floor(store.meta):
            raise InputError(
                store.path,
                f"{why}, and a fork cannot start again before the steps it shares with its "
                "parent: fork the parent again",
            )
        if ckpt.steps:
            # the last kept step must be the one the checkpoint followed
            last = store.read(ckpt.steps - 1, fields=())
            if last.get("step") != ckpt.steps - 1:
                raise StoreCorrupt(
                    store.path, f"step {ckpt.steps - 1} is stored as {last.get('step')}"
                )
        if truncate:
            store.truncate(ckpt.steps)
        return store, ckpt, why
    except BaseException:
        store.close()
        raise


def resume_in_folder(
    run_dir: str | Path,
    on_step: Callable[[Record], None] | None = None,
    checkpoints: CheckpointPolicy | None = None,
    note: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], Path]:
    """Go on with the interrupted run ``run_dir`` (the run folder or its partial folder).

    Returns ``(metrics, run folder)``. ``note`` hears where the run goes on from.
    """
    partial, out = find_interrupted(run_dir)
    try:
        lock = FolderLock(partial)
    except VizlocError as exc:
        raise CannotResume(out, str(exc)) from None
    try:
        store_dir = partial / STORE_DIR
        try:
            meta = verify_store(store_dir)
            if meta.get("status") == "done" and out.exists():
                raise CannotResume(out, "the run is finished (status done): nothing to resume")
            if not isinstance(meta.get("inputs"), dict):
                raise InputError(
                    store_dir / META_NAME,
                    "not a run of `vizloc localize` or `vizloc slam` (its metadata has no "
                    "inputs to resume from)",
                )
            kind = from_meta(meta)
            # another configuration is refused before a write
            load_checkpoint(store_dir, kind.state_types, kind.fingerprint())
        except CannotResume:
            raise
        except (VizlocError, KeyError, TypeError, ValueError) as exc:
            raise CannotResume(out, str(exc)) from None
        try:
            store, start, why = open_for_resume(store_dir, kind)
        except VizlocError as exc:
            raise CannotResume(out, str(exc)) from None
        with store:
            store.update_meta(status="running")
            if note is not None:
                note(f"resuming {out} at step {start.steps} ({why})")
            metrics = complete(kind, store, start, partial, out, checkpoints, on_step)
    finally:
        lock.release()
    return metrics, out
