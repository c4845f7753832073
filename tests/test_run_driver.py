"""The run driver's mechanics on a small kind: the gate, the checkpoint rhythm, a Ctrl-C, finish.

The kind below is a random walk: each step draws from the run's generator, so a checkpoint that
is not where the driver says it is gives other numbers on resume. The driver's clock is
:class:`Clock` here: time passes only while the kind computes a step (``STEP_S``), so the
checkpoint rhythm does not depend on the machine's load.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Generator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.run.checkpoint import HISTORY_DIR, Checkpoint, load_checkpoint
from vizloc.run.driver import (
    ACTIVE_STATUSES,
    FINAL_STATUSES,
    CheckpointPolicy,
    DriveResult,
    RunInterrupted,
    drive,
    finish,
)
from vizloc.run.store import DATA_NAME, INDEX_NAME, RunStore

EAGER = CheckpointPolicy(every=4, min_s=0.0, max_share=1.0, fsync=False)
STEP_S = 1.0  # wall seconds of one step on the clock
STEP_CPU_S = 0.25


class Clock:
    """Stands in for the ``time`` module in :mod:`vizloc.run.driver`: wall and CPU time advance
    by one step's worth when the kind computes a step, and by whatever a test adds."""

    def __init__(self) -> None:
        self.wall = 1000.0  # far from 0: a sum taken for a difference shows
        self.cpu = 300.0

    def step(self) -> None:
        self.wall += STEP_S
        self.cpu += STEP_CPU_S

    def monotonic(self) -> float:
        return self.wall

    def perf_counter(self) -> float:
        return self.wall - 400.0  # another origin, the same rate

    def process_time(self) -> float:
        return self.cpu


@pytest.fixture(autouse=True)
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    from vizloc.run import driver

    fake = Clock()
    monkeypatch.setattr(driver, "time", fake)
    CLOCKS.append(fake)
    yield fake
    CLOCKS.pop()


CLOCKS: list[Clock] = []  # the test's clock, which the kind's steps advance


@dataclass(frozen=True)
class Walk:
    position: float
    seen: np.ndarray  # every position so far


class WalkKind:
    """``total`` steps of a random walk; ``interrupt_at``: a Ctrl-C while computing that step."""

    name = "walk"
    state_types: ClassVar[dict[str, type]] = {"Walk": Walk}
    compress = ("seen",)

    def __init__(self, total: int = 13, interrupt_at: int | None = None, short: int | None = None):
        self._total = total
        self.interrupt_at = interrupt_at
        self.short = short  # the input ends after this many steps (fewer than announced)
        self.closed = 0
        self.exported: list[dict[str, Any]] = []

    def meta(self) -> dict[str, Any]:
        return {"kind": self.name, "status": "running"}

    def fingerprint(self) -> str:
        return f"walk-{self._total}"

    def initial(self) -> Checkpoint:
        rng = np.random.default_rng(5)
        return Checkpoint(0, 0, Walk(0.0, np.zeros(0)), rng.bit_generator.state)

    def total(self) -> int:
        return self._total

    def steps(self, start: Checkpoint) -> Generator[tuple[dict[str, Any], Checkpoint], None, None]:
        rng = start.make_rng()
        state, k = start.state, start.steps
        try:
            while k < (self.short if self.short is not None else self._total):
                if k == self.interrupt_at:
                    raise KeyboardInterrupt
                CLOCKS[-1].step()
                pos = state.position + float(rng.normal())
                state = Walk(pos, np.append(state.seen, pos))
                k += 1
                yield (
                    {"step": k - 1, "position": pos, "seen": state.seen},
                    Checkpoint(k, k, state, rng.bit_generator.state),
                )
        finally:
            self.closed += 1

    def exports(
        self, folder: Path, store: RunStore, last: Checkpoint, timing: Mapping[str, float]
    ) -> dict[str, Any]:
        out = {"steps": len(store), "last": last.steps, **timing}
        self.exported.append(out)
        return out


def _history(store: RunStore) -> list[int]:
    return sorted(int(p.stem) for p in (store.path / HISTORY_DIR).glob("*.bin"))


def _positions(store: RunStore) -> list[float]:
    return [float(store.read(k)["position"]) for k in range(len(store))]


@pytest.fixture()
def reference(tmp_path: Path) -> list[float]:
    kind = WalkKind()
    with RunStore.create(tmp_path / "reference", kind.meta()) as store:
        drive(kind, store, kind.initial(), EAGER)
        return _positions(store)


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"every": 0}, "checkpoint_every"),
        ({"every": 2.5}, "checkpoint_every"),
        ({"min_s": -0.1}, "checkpoint_min_s"),
        ({"min_s": math.nan}, "checkpoint_min_s"),
        ({"max_share": 0.0}, "checkpoint_max_share"),
        ({"max_share": 1.01}, "checkpoint_max_share"),
        ({"max_share": math.nan}, "checkpoint_max_share"),
    ],
)
def test_a_policy_out_of_range_is_refused_naming_its_key(fields: dict, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        CheckpointPolicy(**fields)
    assert exc.value.field == key and str(exc.value).startswith(f"{key}: must be ")


def test_the_policy_bounds_themselves_are_allowed() -> None:
    policy = CheckpointPolicy(every=1, min_s=0.0, max_share=1.0)
    assert (policy.every, policy.min_s, policy.max_share) == (1, 0.0, 1.0)
    assert CheckpointPolicy() == CheckpointPolicy(50, 1.0, 0.05, True)


def test_the_statuses_split_into_active_and_final() -> None:
    assert ACTIVE_STATUSES == ("queued", "running", "paused")
    assert FINAL_STATUSES == ("done", "failed", "interrupted", "corrupt")


def test_every_step_is_stored_in_order_and_reported(tmp_path: Path, reference: list[float]) -> None:
    kind = WalkKind()
    seen: list[int] = []
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER, on_step=lambda r: seen.append(r["step"]))
        assert seen == list(range(13)) and len(store) == 13
        assert [store.read(k)["step"] for k in range(13)] == seen
        assert _positions(store) == reference
        # the kind's compressed array is stored compressed
        raw = store.read_raw(12)
        (hlen,) = struct.unpack_from("<I", raw, 4)
        arrays = {a[0]: a for a in json.loads(raw[8 : 8 + hlen])["a"]}
        assert arrays["seen"][-1] is True
    assert result.last.steps == 13 and result.computed == 13 and result.stopped is False
    # the wall and CPU time of this drive: 13 steps on the clock
    assert result.seconds == 13 * STEP_S and result.cpu_seconds == 13 * STEP_CPU_S
    assert kind.closed == 1


def test_checkpoints_at_the_start_every_n_steps_from_it_and_where_it_stops(tmp_path: Path) -> None:
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER)
        assert _history(store) == [0, 4, 8, 12, 13]
        assert result.checkpoints == 5
        assert result.checkpoint_seconds == 0.0  # no time passes on the clock but in steps
        last = load_checkpoint(store.path, kind.state_types, kind.fingerprint())
        assert last is not None and last.steps == 13
        assert last.state.position == result.last.state.position


def test_the_checkpoint_time_is_the_sum_over_every_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, clock: Clock
) -> None:
    from vizloc.run import driver

    real_save = driver.save_checkpoint

    def slow_save(*args: Any, **kw: Any) -> int:
        clock.wall += 0.5  # each checkpoint takes half a second
        return real_save(*args, **kw)

    monkeypatch.setattr(driver, "save_checkpoint", slow_save)
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER)
    assert result.checkpoints == 5 and result.checkpoint_seconds == 5 * 0.5
    assert result.seconds == 13 * STEP_S + 5 * 0.5


def test_a_checkpoint_costlier_than_its_share_waits_longer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, clock: Clock
) -> None:
    from vizloc.run import driver

    real_save = driver.save_checkpoint

    def slow_save(*args: Any, **kw: Any) -> int:
        clock.wall += 0.5
        return real_save(*args, **kw)

    monkeypatch.setattr(driver, "save_checkpoint", slow_save)
    kind = WalkKind(total=13)
    # 0.5 s a checkpoint at most a tenth of the time: 5 s between two, so every other beat
    policy = CheckpointPolicy(every=4, min_s=0.0, max_share=0.1, fsync=False)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        drive(kind, store, kind.initial(), policy)
        assert _history(store) == [0, 8, 13]


def test_the_rhythm_counts_from_the_checkpoint_a_drive_starts_at(tmp_path: Path) -> None:
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        first = drive(kind, store, kind.initial(), EAGER, gate=iter([True] * 3 + [False]).__next__)
        assert first.stopped and len(store) == 3 and _history(store) == [0, 3]
        again = drive(kind, store, first.last, EAGER)
        assert again.computed == 10 and again.last.steps == 13
        assert _history(store) == [0, 3, 7, 11, 13]


@pytest.mark.parametrize(
    "policy",
    [
        CheckpointPolicy(every=4, min_s=30.0, fsync=False),  # not twice within 30 s
        CheckpointPolicy(every=4, min_s=13.0, fsync=False),  # the end comes first
        CheckpointPolicy(every=20, min_s=0.0, fsync=False),  # no beat before the end
    ],
)
def test_checkpoints_wait_for_the_time_and_their_share(tmp_path: Path, policy) -> None:
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), policy)
        assert _history(store) == [0, 13] and result.checkpoints == 2


def test_the_gate_is_asked_before_each_step_and_stops_between_two(tmp_path: Path) -> None:
    kind = WalkKind(total=13)
    asked: list[int] = []

    def gate() -> bool:
        asked.append(len(store))
        return len(asked) <= 6

    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER, gate=gate)
        assert asked == [0, 1, 2, 3, 4, 5, 6]
        assert result.stopped and result.computed == 6 and len(store) == 6
        assert load_checkpoint(store.path, kind.state_types).steps == 6  # type: ignore[union-attr]
        assert kind.closed == 1
        everything = []
        rest = drive(kind, store, result.last, EAGER, gate=lambda: everything.append(1) or True)
        assert len(everything) == 7 and not rest.stopped  # never asked past the end


def test_an_input_shorter_than_announced_ends_the_drive(tmp_path: Path) -> None:
    kind = WalkKind(total=13, short=9)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER)
        assert len(store) == 9 and result.last.steps == 9 and result.stopped is False
        assert _history(store)[-1] == 9


def test_a_ctrl_c_checkpoints_where_the_run_stopped_and_names_its_folder(
    tmp_path: Path, reference: list[float]
) -> None:
    kind = WalkKind(total=13, interrupt_at=6)
    with RunStore.create(tmp_path / "run" / "s", kind.meta()) as store:
        with pytest.raises(RunInterrupted) as exc:
            drive(kind, store, kind.initial(), EAGER)
        assert exc.value.steps == 6 and exc.value.run_dir == tmp_path / "run"
        assert str(exc.value) == (
            f"interrupted after 6 steps; `vizloc resume {tmp_path / 'run'}` goes on from there"
        )
        assert store.meta["status"] == "interrupted" and store.meta["steps"] == 6
        ckpt = load_checkpoint(store.path, kind.state_types, kind.fingerprint())
        assert ckpt is not None and ckpt.steps == 6 and kind.closed >= 1
        with pytest.raises(RunInterrupted) as named:
            drive(WalkKind(13, interrupt_at=8), store, ckpt, EAGER, run_dir=tmp_path / "x")
        assert named.value.run_dir == tmp_path / "x" and named.value.steps == 8
        back = load_checkpoint(store.path, kind.state_types)
        assert back is not None
        drive(WalkKind(), store, back, EAGER)
        assert _positions(store) == reference


@pytest.mark.parametrize("written", [False, True])
def test_a_ctrl_c_inside_the_append_checkpoints_the_last_step_stored(
    tmp_path: Path, reference: list[float], written: bool
) -> None:
    # The signal lands at the start of step 5's append (nothing stored), or just after its
    # record is written (stored, the loop not told yet): the checkpoint follows the store.
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "run" / "s", kind.meta()) as store:
        append = store.append

        def interrupted_append(record: dict[str, Any], **kw: Any) -> None:
            if record["step"] == 5:
                if written:
                    append(record, **kw)
                raise KeyboardInterrupt
            append(record, **kw)

        store.append = interrupted_append  # type: ignore[method-assign]
        with pytest.raises(RunInterrupted) as exc:
            drive(kind, store, kind.initial(), EAGER)
        stored = 6 if written else 5
        assert len(store) == stored and exc.value.steps == stored
        ckpt = load_checkpoint(store.path, kind.state_types, kind.fingerprint())
        assert ckpt is not None and ckpt.steps == stored
        store.append = append  # type: ignore[method-assign]
        drive(WalkKind(), store, ckpt, EAGER)
        assert _positions(store) == reference


def test_the_checkpoint_never_points_past_what_the_disk_holds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    kind = WalkKind(total=5)
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        monkeypatch.setattr(os, "fsync", fsync)
        drive(kind, store, kind.initial(), CheckpointPolicy(every=100, min_s=0.0, fsync=True))
        monkeypatch.undo()
    # start and end: the store's files, then the checkpoint's temp file and its folder
    tmp = f".checkpoint.bin.tmp{os.getpid()}"
    assert synced == [DATA_NAME, INDEX_NAME, tmp, "s"] * 2
    synced.clear()
    with RunStore.create(tmp_path / "t", kind.meta()) as store:
        monkeypatch.setattr(os, "fsync", fsync)
        drive(kind, store, kind.initial(), CheckpointPolicy(every=100, min_s=0.0, fsync=False))
        monkeypatch.undo()
    assert synced == []


def test_the_history_is_thinned_to_the_disk_the_steps_take(tmp_path: Path) -> None:
    kind = WalkKind(total=30)
    every = CheckpointPolicy(every=1, min_s=0.0, max_share=1.0, fsync=False)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        drive(kind, store, kind.initial(), every)
        kept = _history(store)
        on_disk = sum(p.stat().st_size for p in (store.path / HISTORY_DIR).glob("*.bin"))
        assert kept[0] == 0 and kept[-1] == 30 and len(kept) < 31
        assert on_disk <= store.disk_bytes()


def test_timing_is_the_drive_rate() -> None:
    last = WalkKind().initial()
    result = DriveResult(last, computed=30, seconds=2.0, cpu_seconds=1.5, stopped=False)
    assert result.timing() == {"seconds": 2.0, "cpu_seconds": 1.5, "steps_per_s": 15.0}
    assert DriveResult(last, 0, 0.0, 0.0, False).timing()["steps_per_s"] == 0.0
    assert DriveResult(last, 3, 0.0, 0.0, False).timing()["steps_per_s"] == pytest.approx(3e9)
    assert (result.checkpoints, result.checkpoint_seconds) == (0, 0.0)


def test_finish_sets_the_status_and_writes_the_exports(tmp_path: Path) -> None:
    kind = WalkKind(total=6)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        result = drive(kind, store, kind.initial(), EAGER)
        metrics = finish(kind, tmp_path, store, result, extra={"decode_s": 0.5})
        assert store.meta["status"] == "done" and store.meta["steps"] == 6
        assert store.meta["seconds"] == result.seconds
        assert metrics == {"steps": 6, "last": 6, **result.timing(), "decode_s": 0.5}
        assert finish(kind, tmp_path, store, result) == {"steps": 6, "last": 6, **result.timing()}
    stopped = WalkKind(total=6)
    with RunStore.create(tmp_path / "t", stopped.meta()) as store:
        result = drive(stopped, store, stopped.initial(), EAGER, gate=lambda: False)
        assert finish(stopped, tmp_path, store, result) is None  # nothing to export
        assert store.meta["status"] == "interrupted" and store.meta["steps"] == 0
        assert stopped.exported == []
    assert RunStore.open(tmp_path / "t").meta["status"] == "interrupted"


def test_a_checkpoint_is_written_as_soon_as_its_wait_is_over(tmp_path: Path) -> None:
    policy = CheckpointPolicy(every=4, min_s=4.0, fsync=False)  # 4 steps of 1 s: just enough
    kind = WalkKind(total=13)
    with RunStore.create(tmp_path / "s", kind.meta()) as store:
        drive(kind, store, kind.initial(), policy)
        assert _history(store) == [0, 4, 8, 12, 13]
