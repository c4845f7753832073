"""The run driver: the one loop that turns a run kind's steps into a stored, checkpointed run.

Every run goes through :func:`drive`, whatever made it (``vizloc localize``, ``vizloc slam``,
``vizloc resume``, a dashboard job) and whatever its kind (:mod:`vizloc.run.kinds`):

1. checkpoint the start (:mod:`vizloc.run.checkpoint`);
2. before each step, ask the ``gate`` (pause, single step and cancel live there; a gate that
   returns False stops the run between two steps), then take the kind's next ``(record,
   checkpoint)`` and append the record to the run's :class:`~vizloc.run.store.RunStore`;
3. checkpoint every ``policy.every`` steps from the start (the first such step once the time
   allows it), but at most once per ``policy.min_s`` seconds (an
   fsync'ed checkpoint of a visual run costs ~30 ms, see ``bench/checkpoint.py``) and never
   taking more than ``policy.max_share`` of the time (a SLAM run's state holds its whole
   map history, so its checkpoints grow with the run), and where the run stops;
4. report each stored step to ``on_step``.

Every checkpoint is also kept in the store's ``checkpoints/`` (a hard link, thinned to a bounded
count and to no more disk than the steps take), so a fork at step k starts from a state near k
instead of recomputing from step 0 (:mod:`vizloc.run.fork`).

A Ctrl-C between two steps checkpoints where the run stopped, marks the store
``interrupted`` and raises :class:`RunInterrupted`. A run killed any other way keeps its last
checkpoint; resuming from it (:mod:`vizloc.run.resume`) gives the steps of an uninterrupted
run, byte for byte. :func:`finish` then sets the store's status and writes the kind's exports.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from vizloc.errors import ConfigError
from vizloc.run.checkpoint import Checkpoint, keep_in_history, save_checkpoint
from vizloc.run.kinds import Record, RunKind
from vizloc.run.store import RunStore


class RunStatus(StrEnum):
    """Where a run stands (a store's ``meta["status"]``, the dashboard's catalogue)."""

    QUEUED = "queued"  # waiting for a compute slot
    RUNNING = "running"
    PAUSED = "paused"  # parked between two steps
    DONE = "done"  # every step computed, exports written
    FAILED = "failed"
    INTERRUPTED = "interrupted"  # stopped between two steps; resumable from its checkpoint
    CORRUPT = "corrupt"  # its folder is damaged


ACTIVE_STATUSES = tuple(s.value for s in (RunStatus.QUEUED, RunStatus.RUNNING, RunStatus.PAUSED))
FINAL_STATUSES = tuple(s.value for s in RunStatus if s.value not in ACTIVE_STATUSES)


@dataclass(frozen=True)
class CheckpointPolicy:
    """When a run writes its checkpoint (besides the start and where it stops).

    every: steps between two checkpoints, at least.
    min_s: and at least this long between two [s].
    max_share: and at least the last checkpoint's cost / max_share between two: checkpoints
        take at most this share of the run's time.
    fsync: flush the store and the checkpoint to the disk (survives a power cut too).
    """

    every: int = 50
    min_s: float = 1.0
    max_share: float = 0.05
    fsync: bool = True

    def __post_init__(self) -> None:
        if int(self.every) != self.every or self.every < 1:
            raise ConfigError("checkpoint_every", f"must be an integer >= 1, got {self.every!r}")
        if not self.min_s >= 0:
            raise ConfigError("checkpoint_min_s", f"must be >= 0, got {self.min_s!r}")
        if not 0 < self.max_share <= 1:
            raise ConfigError("checkpoint_max_share", f"must be in (0, 1], got {self.max_share!r}")


class RunInterrupted(KeyboardInterrupt):
    """A Ctrl-C stopped the run between two steps; its checkpoint is where it stopped."""

    def __init__(self, run_dir: Path, steps: int) -> None:
        self.run_dir = run_dir
        self.steps = steps
        super().__init__(
            f"interrupted after {steps} steps; `vizloc resume {run_dir}` goes on from there"
        )


@dataclass(frozen=True)
class DriveResult:
    """How a drive ended.

    last: the checkpoint after the last stored step.
    computed: steps computed by this drive (the store holds ``last.steps``).
    seconds, cpu_seconds: wall and CPU time of this drive [s].
    stopped: the gate stopped it before the kind ran out of steps.
    checkpoints, checkpoint_seconds: how many checkpoints it wrote, and the wall time they took.
    """

    last: Checkpoint
    computed: int
    seconds: float
    cpu_seconds: float
    stopped: bool
    checkpoints: int = 0
    checkpoint_seconds: float = 0.0

    def timing(self) -> dict[str, float]:
        """``seconds``, ``cpu_seconds``, ``steps_per_s`` of this drive (for the metrics)."""
        return {
            "seconds": self.seconds,
            "cpu_seconds": self.cpu_seconds,
            "steps_per_s": self.computed / max(self.seconds, 1e-9),
        }


def drive(
    kind: RunKind,
    store: RunStore,
    start: Checkpoint,
    policy: CheckpointPolicy,
    gate: Callable[[], bool] | None = None,
    on_step: Callable[[Record], None] | None = None,
    run_dir: Path | None = None,
) -> DriveResult:
    """Append the steps from ``start`` on to ``store`` (see the module docstring).

    ``gate`` is asked before every step but the ones past the run's end; ``run_dir`` is the
    folder a :class:`RunInterrupted` names (default: the store's parent).
    """
    key = kind.fingerprint()

    spent = [0, 0.0]  # checkpoints written, seconds

    def checkpoint(ckpt: Checkpoint) -> float:
        """Write ``ckpt``; the seconds it took."""
        began = time.monotonic()
        if policy.fsync:
            store.sync()  # the checkpoint never points past what the disk holds
        save_checkpoint(store.path, ckpt, kind.state_types, key, fsync=policy.fsync)
        keep_in_history(store.path, ckpt.steps, budget_bytes=store.disk_bytes())
        took = time.monotonic() - began
        spent[0] += 1
        spent[1] += took
        return took

    started, cpu_started = time.perf_counter(), time.process_time()
    total = kind.total()
    cost = checkpoint(start)
    last, saved_at = start, time.monotonic()
    stopped = False
    steps = kind.steps(start)
    pending: Checkpoint | None = None  # the checkpoint after a record not yet known stored
    try:
        while last.steps < total:
            if gate is not None and not gate():
                stopped = True
                break
            item = next(steps, None)
            if item is None:
                break
            record, pending = item
            store.append(record, compress=kind.compress)
            last, pending = pending, None
            if on_step is not None:
                on_step(record)
            wait_s = max(policy.min_s, cost / policy.max_share)
            on_beat = (last.steps - start.steps) % policy.every == 0
            if on_beat and time.monotonic() - saved_at >= wait_s:
                cost = checkpoint(last)
                saved_at = time.monotonic()
    except KeyboardInterrupt:
        steps.close()
        # A Ctrl-C can land between a step and its append, or inside the append: the
        # checkpoint is the one after the last step the store holds.
        if pending is not None and len(store) == pending.steps:
            last = pending
        checkpoint(last)
        store.update_meta(status="interrupted", steps=len(store))
        raise RunInterrupted(run_dir or store.path.parent, last.steps) from None
    finally:
        steps.close()
    checkpoint(last)  # where it stopped: a resume goes on exactly from here
    return DriveResult(
        last,
        last.steps - start.steps,
        time.perf_counter() - started,
        time.process_time() - cpu_started,
        stopped,
        int(spent[0]),
        float(spent[1]),
    )


def finish(
    kind: RunKind,
    folder: Path,
    store: RunStore,
    result: DriveResult,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any] | None:
    """Set the store's final status (``interrupted`` when the gate stopped the run, else
    ``done``) and write the kind's exports of the steps stored (None when there are none)."""
    status = "interrupted" if result.stopped else "done"
    store.update_meta(status=status, seconds=result.seconds, steps=len(store))
    if len(store) == 0:
        return None
    timing = {**result.timing(), **(extra or {})}
    return kind.exports(folder, store, result.last, timing)
