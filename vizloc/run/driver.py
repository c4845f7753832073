"""The checkpointed step loop of a command-line run, and the lock of its partial folder.

``vizloc localize`` computes a run in a *partial folder* beside the run folder it was asked
for (``runs/.r1.partial`` for ``-o runs/r1``) and renames it when the run is complete. While it
computes, the loop here appends every step to the run's store and writes a checkpoint
(:mod:`vizloc.run.checkpoint`) at step 0, every ``every`` steps but at most one per ``min_s``
seconds (an fsync'ed checkpoint costs ~30 ms, see ``bench/checkpoint.py``), and where a Ctrl-C
stops it. A run killed any other way keeps its last checkpoint; ``vizloc resume runs/r1``
(:func:`vizloc.route.run.resume_localization`) goes on from there, and the steps come out the same
as those of an uninterrupted run.

The partial folder is locked (``flock`` on the folder itself) while a process computes in it,
so a second ``vizloc resume`` of a run that is still computing is refused; the kernel drops
the lock when the process dies, however it dies.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vizloc.errors import VizlocError
from vizloc.io.sources import open_source
from vizloc.route.engine import LocalizeContext, Step, localize_steps
from vizloc.run.checkpoint import Checkpoint, save_checkpoint
from vizloc.run.store import RunStore

PARTIAL_SUFFIX = ".partial"


@dataclass(frozen=True)
class CheckpointPolicy:
    """When a run writes its checkpoint (besides step 0 and where it stops).

    every: steps between two checkpoints, at least.
    min_s: and at least this long between two [s].
    fsync: flush the store and the checkpoint to the disk (survives a power cut too).
    """

    every: int = 50
    min_s: float = 1.0
    fsync: bool = True

    def validate(self) -> None:
        from vizloc.errors import ConfigError

        if self.every < 1:
            raise ConfigError("checkpoint_every", f"must be >= 1, got {self.every}")
        if not self.min_s >= 0:
            raise ConfigError("checkpoint_min_s", f"must be >= 0, got {self.min_s}")


class RunInterrupted(KeyboardInterrupt):
    """A Ctrl-C stopped the run between two steps; its checkpoint is where it stopped."""

    def __init__(self, run_dir: Path, steps: int) -> None:
        self.run_dir = run_dir
        self.steps = steps
        super().__init__(
            f"interrupted after {steps} steps; `vizloc resume {run_dir}` goes on from there"
        )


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


def compute_steps(
    ctx: LocalizeContext,
    query: str | Path,
    store: RunStore,
    start: Checkpoint,
    key: str,
    run_dir: Path,
    policy: CheckpointPolicy,
    progress: Callable[[Step], None] | None = None,
) -> float:
    """Append the steps from ``start`` on to ``store``, checkpointing as ``policy`` says.

    Returns the seconds spent. A Ctrl-C between two steps checkpoints where the run stopped,
    marks the store ``interrupted`` and raises :class:`RunInterrupted` (naming ``run_dir``).
    """

    def checkpoint(ckpt: Checkpoint) -> None:
        if policy.fsync:
            store.sync()  # the checkpoint never points past what the disk holds
        save_checkpoint(store.path, ckpt, key, fsync=policy.fsync)

    started = time.perf_counter()
    checkpoint(start)
    last, saved, saved_at = start, start.steps, time.monotonic()
    try:
        with open_source(query, fps=ctx.cfg.fps) as src:
            steps = localize_steps(ctx, src, start)
            try:
                for step, after in steps:
                    store.append(step.to_record())
                    last = after
                    if progress is not None:
                        progress(step)
                    if (
                        last.steps - saved >= policy.every
                        and time.monotonic() - saved_at >= policy.min_s
                    ):
                        checkpoint(last)
                        saved, saved_at = last.steps, time.monotonic()
            finally:
                steps.close()
    except KeyboardInterrupt:
        checkpoint(last)
        store.update_meta(status="interrupted", steps=len(store))
        raise RunInterrupted(run_dir, last.steps) from None
    checkpoint(last)  # at the end: a run killed before its rename resumes with nothing to do
    return time.perf_counter() - started
