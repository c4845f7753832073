"""Resuming a command-line run that was interrupted (``vizloc resume RUN_DIR``).

``vizloc localize … -o runs/r1`` computes in ``runs/.r1.partial`` (:mod:`vizloc.run.driver`).
When it is killed (``kill -9``, a power cut, a Ctrl-C) that folder stays, with the run's store
and its last checkpoint. :func:`resume_localization` finds it from ``runs/r1`` (or is given it),
rebuilds the run's context from the store's metadata (``config``, ``seed`` and the absolute
``inputs`` paths: map, query, truth, tolerance, odometry), cuts the store back to the
checkpoint (:func:`vizloc.route.run.open_for_resume`), computes the remaining steps and renames the
folder to ``runs/r1``. The steps equal those of an uninterrupted run, byte for byte.

Before anything is written the whole store is checked read-only (every record's checksum and
step number, the index, the metadata) and the checkpoint is matched to the configuration, so a
refusal (not a run folder, a finished run, a run computing elsewhere, a damaged store, another
configuration) changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from vizloc.errors import InputError, VizlocError
from vizloc.route.engine import LocalizeConfig, Step, make_context, run_fingerprint
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import load_map
from vizloc.route.run import STORE_DIR, finish_run, load_speed_csv, make_truth, open_for_resume
from vizloc.run.checkpoint import load_checkpoint
from vizloc.run.driver import (
    CheckpointPolicy,
    FolderLock,
    partial_dir,
    run_dir_of,
)
from vizloc.run.store import META_NAME, RunStore, StoreCorrupt


class CannotResume(VizlocError):
    """A run folder that cannot be resumed; the message names it and says why."""

    def __init__(self, run_dir: Path, reason: str) -> None:
        self.run_dir = run_dir
        super().__init__(f"cannot resume {run_dir}: {reason}")


def config_from_meta(cfg: Mapping[str, Any]) -> LocalizeConfig:
    """The :class:`LocalizeConfig` of a store's ``config`` (``asdict`` of it) back."""
    fields = dict(cfg)
    try:
        fields["filter"] = RouteFilterConfig(**fields["filter"])
        return LocalizeConfig(**fields)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"the run's config does not fit this vizloc ({exc})") from None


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


def resume_localization(
    run_dir: str | Path,
    progress: Callable[[Step], None] | None = None,
    checkpoints: CheckpointPolicy | None = None,
    note: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], Path]:
    """Go on with the interrupted run ``run_dir`` (the run folder or its partial folder).

    Returns ``(metrics, run folder)``. ``note`` hears where the run goes on from.
    """
    partial, out = find_interrupted(run_dir)
    policy = checkpoints or CheckpointPolicy()
    policy.validate()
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
            if meta.get("kind") != "visual" or not isinstance(meta.get("inputs"), dict):
                raise InputError(
                    store_dir / META_NAME,
                    "not a run of `vizloc localize` (its metadata has no inputs to resume from)",
                )
            inputs = meta["inputs"]
            seed = int(meta["seed"])
            cfg = config_from_meta(meta["config"])
            kmap = load_map(inputs["map"])
            truth = make_truth(kmap, inputs["truth"], inputs["tolerance"])
            odometry = None if inputs["odometry"] is None else load_speed_csv(inputs["odometry"])
            ctx = make_context(kmap, cfg, truth, odometry)
            key = run_fingerprint(ctx, seed)
            load_checkpoint(store_dir, key)  # another configuration is refused before a write
        except CannotResume:
            raise
        except (VizlocError, KeyError, TypeError, ValueError) as exc:
            raise CannotResume(out, str(exc)) from None
        store, start, why = open_for_resume(store_dir, ctx, seed)
        with store:
            store.update_meta(status="running")
            if note is not None:
                note(f"resuming {out} at step {start.steps} ({why})")
            metrics = finish_run(
                ctx, inputs["query"], store, start, key, partial, out, policy, progress
            )
    finally:
        lock.release()
    return metrics, out
