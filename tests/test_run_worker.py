"""A run's steps computed in a child process equal the steps computed on the caller's thread."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import InputError, VizlocError
from vizloc.route.engine import LocalizeConfig, initial_checkpoint, make_context
from vizloc.route.keyframes import MapBuildConfig, build_map, load_map
from vizloc.route.run import run_inputs
from vizloc.route.truth import make_truth
from vizloc.route.worker import records_here, records_in_child
from vizloc.run.child_iter import WorkerKilled, iterate_in_child


@pytest.fixture(scope="module")
def built(route_folders, tmp_path_factory):
    ref, query = route_folders
    root = tmp_path_factory.mktemp("worker")
    build_map(ref, root / "map", MapBuildConfig(spacing_m=2.0, keyframe_spacing_m=2.0))
    return root / "map", query


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        if isinstance(a[name], np.ndarray):
            np.testing.assert_array_equal(a[name], b[name])
        else:
            assert a[name] == b[name], name


def test_child_records_equal_records_here_from_the_start_and_from_a_checkpoint(built):
    map_dir, query = built
    kmap = load_map(map_dir)
    cfg = LocalizeConfig(stride=2)
    ctx = make_context(kmap, cfg, make_truth(kmap, "index", 2.0))
    start = initial_checkpoint(ctx, seed=5)
    here = list(records_here(ctx, query, start))
    inputs = run_inputs(map_dir, query, "index", 2.0, None)
    child = list(records_in_child(inputs, cfg, 5, start))
    assert len(here) == len(child) == 60
    for (ra, ca), (rb, cb) in zip(here, child, strict=True):
        _same(ra, rb)
        assert (ca.steps, ca.next_frame) == (cb.steps, cb.next_frame)
        assert ca.rng_state == cb.rng_state
    # resuming in a child from the checkpoint after step 20 gives the same later steps
    later = list(records_in_child(inputs, cfg, 5, here[19][1]))
    assert len(later) == 40
    for (ra, _), (rb, _) in zip(here[20:], later, strict=True):
        _same(ra, rb)


def test_errors_in_the_child_arrive_as_the_same_errors(tmp_path):
    missing = tmp_path / "nothing.mp4"
    with pytest.raises(InputError, match="does not exist") as err:
        list(iterate_in_child("vizloc.io.sources:open_source", str(missing)))
    assert err.value.path == str(missing)
    with pytest.raises(VizlocError, match="ZeroDivisionError"):
        list(iterate_in_child("operator:truediv", 1, 0))


def _children_of(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_a_child_stopped_and_continued_mid_write_still_delivers_every_item_intact(monkeypatch):
    # A debugger or profiler (py-spy) stops the child with signals; a pipe write interrupted
    # so returns a partial count. With PYTHONUNBUFFERED=1 the child's stdout is a raw FileIO
    # whose write() is one syscall: the bytes it did not write were lost and the stream broke
    # (seen as "UnpicklingError: pickle data was truncated" in a run under py-spy).
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    item = bytes(range(256)) * 8192  # 2 MiB: more than the pipe holds
    before = set(_children_of(os.getpid()))
    items = iterate_in_child("itertools:repeat", item, 40)
    got = [next(items)]
    children = sorted(set(_children_of(os.getpid())) - before)
    assert len(children) == 1
    stop = threading.Event()

    def poke() -> None:
        try:
            while not stop.is_set():
                os.kill(children[0], signal.SIGSTOP)
                time.sleep(0.002)
                os.kill(children[0], signal.SIGCONT)
                time.sleep(0.002)
        except ProcessLookupError:  # the child wrote its last item and ended
            pass

    poker = threading.Thread(target=poke, daemon=True)
    poker.start()
    try:
        for x in items:
            got.append(x)
            time.sleep(0.01)  # a slow reader: the child blocks in write() most of the time
    finally:
        stop.set()
        poker.join()
        items.close()
    assert len(got) == 40
    assert all(x == item for x in got)


def test_the_run_worker_child_does_not_import_the_report_stack():
    # A dashboard run's child imports vizloc.route.worker before its first step; matplotlib
    # (the report's figures) was half of its ~1 s start-up, paid by every run.
    code = (
        "import sys, vizloc.run.child_iter, vizloc.route.worker, vizloc.route.describe\n"
        "print(','.join(sorted(n for n in ('matplotlib', 'vizloc.route.report') if n in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_a_child_killed_before_it_reads_its_task_is_a_worker_killed() -> None:
    # kill -9 of a run's child right after it started (the chaos bench's race): the parent's
    # write of the task meets a closed pipe. That is an interruption, like a kill later on (a
    # resumable run), not an OSError that fails the run.
    before = set(_children_of(os.getpid()))
    task = bytes(64 << 20)  # more than the pipe holds: the write waits for the child to read
    killed = threading.Event()

    def kill_the_child() -> None:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            for pid in set(_children_of(os.getpid())) - before:
                os.kill(pid, signal.SIGKILL)
                killed.set()
                return
            time.sleep(0.001)

    killer = threading.Thread(target=kill_the_child)
    killer.start()
    with pytest.raises(WorkerKilled, match="signal 9"):
        list(iterate_in_child("builtins:len", task))
    killer.join()
    assert killed.is_set()


@pytest.mark.parametrize("grace_s", [0.0, 20.0])
def test_closing_early_with_a_grace_lets_the_child_clean_up(tmp_path, monkeypatch, grace_s):
    # A sweep's child cancels its Ray workers and waits for them in a `finally`: closed with a
    # grace it is asked to stop (SIGTERM) and that block runs; without one it is killed at once.
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    mark = tmp_path / "closed"
    items = iterate_in_child("helpers:count_then_mark", str(mark), grace_s=grace_s)
    assert [next(items) for _ in range(3)] == [0, 1, 2]
    items.close()
    assert mark.exists() == (grace_s > 0)


def test_a_child_terminated_mid_work_is_still_a_worker_killed(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    before = set(_children_of(os.getpid()))
    items = iterate_in_child("helpers:count_then_mark", str(tmp_path / "closed"))
    next(items)
    (child,) = set(_children_of(os.getpid())) - before
    os.kill(child, signal.SIGTERM)
    with pytest.raises(WorkerKilled) as info:
        for _ in items:
            pass
    assert info.value.signal_number == signal.SIGTERM
    assert (tmp_path / "closed").exists()  # it cleaned up on the way


def _handed_over(path: Path) -> int:
    try:
        return int(path.read_text() or 0)
    except (FileNotFoundError, ValueError):  # not written yet, or caught mid-write
        return 0


@pytest.mark.parametrize("read_ahead", [0, 12])
def test_read_ahead_lets_the_child_run_ahead_of_a_busy_reader(tmp_path, monkeypatch, read_ahead):
    # Items of 0.5 MB: the 1 MB pipe alone holds two, so a reader busy for a while parks the
    # child after about three; reading ahead on a thread it goes on to the queue's depth.
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    count = tmp_path / "count"
    size = 512 << 10
    items = iterate_in_child("helpers:counted_items", str(count), 30, size, read_ahead=read_ahead)
    first = next(items)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and _handed_over(count) < read_ahead + 1:
        time.sleep(0.05)
    time.sleep(0.5)  # then whatever more it would do
    ahead = _handed_over(count)
    if read_ahead:
        assert read_ahead + 1 <= ahead <= read_ahead + 5  # the queue, the thread's item, the pipe
    else:
        assert ahead <= 5
    rest = list(items)
    assert [first, *rest] == [bytes([i]) * size for i in range(30)]


def test_closed_early_a_read_ahead_ends_its_thread_and_the_child(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    before = set(_children_of(os.getpid()))
    items = iterate_in_child(
        "helpers:counted_items", str(tmp_path / "count"), 1000, 256 << 10, read_ahead=4
    )
    next(items)
    assert len(set(_children_of(os.getpid())) - before) == 1
    time.sleep(0.3)  # the thread's queue is full and the child parked on the pipe
    items.close()
    assert set(_children_of(os.getpid())) - before == set()
    assert not [t for t in threading.enumerate() if t.name == "vizloc-prefetch"]


def test_errors_and_kills_come_through_a_read_ahead(tmp_path, monkeypatch):
    with pytest.raises(VizlocError, match="ZeroDivisionError"):
        list(iterate_in_child("operator:truediv", 1, 0, read_ahead=4))
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    before = set(_children_of(os.getpid()))
    items = iterate_in_child("helpers:count_then_mark", str(tmp_path / "closed"), read_ahead=4)
    next(items)
    (child,) = set(_children_of(os.getpid())) - before
    os.kill(child, signal.SIGKILL)
    with pytest.raises(WorkerKilled, match="signal 9"):
        for _ in items:
            pass
