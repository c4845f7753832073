"""A PF-SLAM run stopped anywhere resumes to the steps of an uninterrupted run, byte for byte.

The run driver checkpoints a SLAM run like a visual one: the filter state (particles, the map,
the loop-closure history) and the RNG state. A run cut at step k by its gate (a cancel) and
resumed, and a ``vizloc slam`` killed with SIGKILL and resumed with ``vizloc resume``, must
store exactly the records and write exactly the exports of a run that was never stopped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vizloc.run.checkpoint import load_checkpoint
from vizloc.run.driver import CheckpointPolicy, drive, finish
from vizloc.run.folder import partial_dir, run_in_folder
from vizloc.run.resume import open_for_resume
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.slam.run_slam import STATE_TYPES, OdometryNoise, SlamRun

EVERY = 5
POLICY = CheckpointPolicy(every=EVERY, min_s=0.0, fsync=False)


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated CARMEN log of two laps of a box room (loop closure has work to do)."""
    poses = loop_poses(80)
    root = tmp_path_factory.mktemp("slam-resume")
    return write_carmen(
        root / "room-corrected.log.gz", poses, simulate(poses, box_room(), n_beams=180)
    )


def _run(log: Path) -> SlamRun:
    cfg = SlamConfig(n_particles=12, grid=GridConfig(initial_size_m=12.0, free_ray_max_m=12.0))
    return SlamRun(log, cfg, seed=7, odometry_noise=OdometryNoise(0.02, 0.01), snapshot_every=10)


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
        and p.name not in ("meta.json", "metrics.json", "checkpoint.bin")
        and "checkpoints" not in p.parts
    }


@pytest.fixture(scope="module")
def uninterrupted(log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    run_in_folder(_run(log), out, POLICY)
    return out


def test_a_slam_run_cut_by_its_gate_resumes_to_the_uninterrupted_records(
    log: Path, uninterrupted: Path, tmp_path: Path
) -> None:
    run = _run(log)
    folder = tmp_path / "run"
    folder.mkdir()
    calls = iter(range(10_000))
    with RunStore.create(folder / "store", run.meta()) as store:
        result = drive(run, store, run.initial(), POLICY, gate=lambda: next(calls) < 23)
        assert result.stopped and len(store) == 23
        finish(run, folder, store, result)
        assert store.meta["status"] == "interrupted"
    ckpt = load_checkpoint(folder / "store", STATE_TYPES, run.fingerprint())
    assert ckpt is not None and ckpt.steps == 23  # where it stopped, not the last rhythm point
    again = _run(log)
    store, start, why = open_for_resume(folder / "store", again)
    assert (start.steps, why) == (23, "checkpoint")
    with store:
        result = drive(again, store, start, POLICY)
        assert not result.stopped
        finish(again, folder, store, result)
    assert _tree(folder) == _tree(uninterrupted)


def test_a_killed_vizloc_slam_resumes_byte_for_byte(
    log: Path, uninterrupted: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    args = [
        sys.executable,
        "-c",
        "import sys; from vizloc.run.folder import run_in_folder; "
        "from tests.test_slam_resume import _run, POLICY; "
        "run_in_folder(_run(__import__('pathlib').Path(sys.argv[1])), sys.argv[2], POLICY)",
        str(log),
        str(out),
    ]
    proc = subprocess.Popen(args, cwd=Path(__file__).parent.parent)
    store = partial_dir(out) / "store"
    deadline = time.monotonic() + 120
    os.kill(proc.pid, signal.SIGSTOP)  # let it go in slices; read the checkpoint while held
    try:
        while True:
            assert proc.poll() is None, "the run ended before it was killed"
            try:
                ckpt = load_checkpoint(store, STATE_TYPES)
            except Exception:  # being renamed into place: look again
                ckpt = None
            if ckpt is not None and ckpt.steps >= 3 * EVERY:
                break
            assert time.monotonic() < deadline, "no checkpoint appeared"
            os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.01)
            os.kill(proc.pid, signal.SIGSTOP)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert partial_dir(out).is_dir() and not out.exists()
    r = subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", "resume", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr and "checkpoint" in r.stderr
    assert _tree(out) == _tree(uninterrupted)
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (80, 8)


def test_a_slam_checkpoint_restores_the_whole_filter_state(log: Path, tmp_path: Path) -> None:
    run = _run(log)
    steps = run.steps(run.initial())
    for _ in range(30):
        _, after = next(steps)
    steps.close()
    with RunStore.create(tmp_path / "s", run.meta()) as store:
        from vizloc.run.checkpoint import save_checkpoint

        save_checkpoint(store.path, after, STATE_TYPES, "k", fsync=False)
    back = load_checkpoint(tmp_path / "s", STATE_TYPES, "k")
    assert back is not None and back.steps == 30 and back.rng_state == after.rng_state
    a, b = after.state.filter, back.state.filter
    np.testing.assert_array_equal(a.particles, b.particles)
    np.testing.assert_array_equal(a.grid.units, b.grid.units)
    assert a.grid.origin_xy_m == b.grid.origin_xy_m
    assert a.history is not None and b.history is not None
    assert len(a.history.scans) == len(b.history.scans) == 30
    np.testing.assert_array_equal(a.history.poses, b.history.poses)
    assert [k for k, _ in a.history.snapshots] == [k for k, _ in b.history.snapshots]
