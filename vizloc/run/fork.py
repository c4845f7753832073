"""Forks: a run that shares its parent's steps up to step k and goes on with other parameters.

A fork of run P at step k holds P's steps ``0 … k`` byte for byte, and from step ``k + 1`` on
computes with its own parameters from the exact filter and RNG state P had after step k. That
state is P's checkpoint nearest before step k + 1 (the last one, or one its store kept,
:func:`vizloc.run.checkpoint.keep_in_history`) with P's steps from there recomputed to k; or
without one, from step 0 with P's own parameters (from P's parent's state where P is itself a fork); every
recomputed step is checked against P's stored one (a step that recomputes differently stops
the fork: the parent was made by another vizloc).

So a fork with unchanged parameters is P again (the same ``steps.dat``, the same exports), and
a fork with changed ones differs from step k + 1 on only. What cannot change in a fork (the
map, the query, the particle count, a SLAM run's grid) is each kind's ``FORK_FIXED``; its
``forked(meta, params)`` refuses those keys, naming them. The fork's store metadata says where
it came from: ``meta["fork"] = {"parent": …, "step": k, "params": {…}}``; a fork resumes like
any run, but never from step 0 (that would compute its shared steps with its own parameters).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.run.checkpoint import Checkpoint, load_checkpoint, nearest_in_history
from vizloc.run.driver import CheckpointPolicy, RunInterrupted
from vizloc.run.folder import STORE_DIR, FolderLock, complete, partial_dir
from vizloc.run.kinds import Record, RunKind, from_meta, kind_module
from vizloc.run.store import RunStore, encode_record

FORK_KEY = "fork"


def forked_run(
    parent_meta: Mapping[str, Any], params: Mapping[str, Any], worker: str = "thread"
) -> RunKind:
    """The fork's run: the parent's (from its store's metadata) with ``params`` over its
    configuration (nested or dotted keys; ConfigError naming a key that cannot change)."""
    module = kind_module(str(parent_meta.get("kind", "visual")))
    run: RunKind = module.forked(parent_meta, params, worker=worker)
    return run


def state_after(store: RunStore, run: RunKind, k: int) -> Checkpoint:
    """The checkpoint after step ``k`` of the run ``run`` whose steps are in ``store``.

    From its stored checkpoint when that is at or before step k + 1; else recomputed, each
    step checked byte for byte against the stored one: from step 0, or for a fork from its
    parent's state after the steps they share (asked of the parent's folder, recursively).
    """
    key = run.fingerprint()
    ckpt = load_checkpoint(store.path, run.state_types, key)
    if ckpt is None or ckpt.steps > k + 1:
        ckpt = nearest_in_history(store.path, run.state_types, key, k + 1)
    if ckpt is not None:
        start = ckpt
    else:
        fork = store.meta.get(FORK_KEY)
        if isinstance(fork, Mapping):
            shared = int(fork["step"])
            parent_store = Path(str(fork["parent"])) / STORE_DIR
            if not (parent_store / "meta.json").is_file():
                raise VizlocError(
                    f"{store.path}: its parent run {fork['parent']} is gone, so its state at "
                    f"step {k} cannot be recomputed"
                )
            with RunStore.open(parent_store) as parent:
                start = state_after(parent, from_meta(parent.meta), min(k, shared))
            if k <= shared:
                return start
        else:
            start = run.initial()
    if start.steps == k + 1:
        return start
    after = start
    steps = run.steps(start)
    try:
        for j in range(start.steps, k + 1):
            item = next(steps, None)
            if item is None:
                raise VizlocError(f"{store.path}: the run ends before step {j}")
            record, after = item
            if encode_record(record, run.compress) != store.read_raw(j):
                raise VizlocError(
                    f"{store.path}: step {j} recomputes differently from the stored one (was it "
                    "made by another vizloc version?): cannot fork it there"
                )
    finally:
        steps.close()
    return after


def start_fork(
    parent: RunStore,
    k: int,
    params: Mapping[str, Any],
    store_dir: Path,
    worker: str = "thread",
    parent_name: str | None = None,
) -> tuple[RunKind, RunStore, Checkpoint]:
    """Create the fork's store in ``store_dir`` with the parent's steps ``0 … k``.

    Returns ``(the fork's run, its store, the checkpoint to drive it from)``. Nothing is
    written before the parameters and the step are checked.
    """
    n = len(parent)
    if int(k) != k or not 0 <= k < n:
        raise ConfigError(
            "step", f"must be a stored step of the parent run, 0 … {n - 1}, got {k!r}"
        )
    meta = parent.meta
    # the shared steps are recomputed where the fork's steps compute (the dashboard: a child
    # process, as its runs were), never with what the calling process holds
    parent_run = from_meta(meta, worker)
    child = forked_run(meta, params, worker)
    start = state_after(parent, parent_run, int(k))
    fork = {
        "parent": parent_name or str(parent.path.parent),
        "step": int(k),
        "params": dict(params),
    }
    store = RunStore.create(store_dir, {**child.meta(), FORK_KEY: fork})
    try:
        for j in range(int(k) + 1):
            store.append_raw(parent.read_raw(j))
    except BaseException:
        store.close()
        raise
    return child, store, start


def fork_in_folder(
    parent_dir: str | Path,
    k: int,
    params: Mapping[str, Any],
    out_dir: str | Path,
    policy: CheckpointPolicy | None = None,
    on_step: Callable[[Record], None] | None = None,
) -> dict[str, Any]:
    """``vizloc fork PARENT --step K -o OUT``: the fork computed into ``out_dir`` atomically
    (as :func:`vizloc.run.folder.run_in_folder`); its metrics over its whole timeline."""
    parent_dir = Path(parent_dir)
    store_dir = parent_dir / STORE_DIR
    if not (store_dir / "meta.json").is_file():
        raise InputError(parent_dir, "not a vizloc run folder (it holds no store/meta.json)")
    out = Path(out_dir)
    partial = partial_dir(out)
    if out.exists() or partial.exists():
        raise VizlocError(f"{out}: run folder already exists")
    with RunStore.open(store_dir) as parent:
        out.parent.mkdir(parents=True, exist_ok=True)
        partial.mkdir()
        lock = FolderLock(partial)
        try:
            child, store, start = start_fork(
                parent, k, params, partial / STORE_DIR, parent_name=str(parent_dir.resolve())
            )
            with store:
                return complete(child, store, start, partial, out, policy, on_step)
        except RunInterrupted:
            raise
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        finally:
            lock.release()


def fork_floor(meta: Mapping[str, Any]) -> int:
    """The fewest steps a resume of this run may start from (a fork: its shared steps)."""
    fork = meta.get(FORK_KEY)
    return int(fork["step"]) + 1 if isinstance(fork, Mapping) else 0
