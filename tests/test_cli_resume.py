"""``vizloc resume``: a real ``vizloc localize`` process killed mid-run (SIGKILL, Ctrl-C) goes
on from its checkpoint to exactly the steps of an uninterrupted run; bad input is refused with
the folder's name and changes nothing."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import interruptible_popen

from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import STATE_TYPES
from vizloc.run.checkpoint import load_checkpoint
from vizloc.run.folder import partial_dir
from vizloc.run.store import DATA_NAME, INDEX_NAME, META_NAME, RunStore
from vizloc.synth.drive import SynthConfig, generate_drive

CHECKPOINT_EVERY = 10


def _vizloc(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", *map(str, args)],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 275-frame query drive, its track and the map of the reference drive."""
    root = tmp_path_factory.mktemp("resume-drive")
    generate_drive(root / "drive", SynthConfig(duration_s=30, fps=8, width_px=160, height_px=120))
    build_map(
        root / "drive" / "map.mp4",
        root / "map",
        MapBuildConfig(),
        track=root / "drive" / "map_track.csv",
    )
    return {
        "map": root / "map",
        "query": root / "drive" / "query.mp4",
        "truth": root / "drive" / "query_track.csv",
    }


def _localize_args(drive: dict[str, Path], out: Path) -> list[str | Path]:
    return [
        "localize",
        "--map",
        drive["map"],
        drive["query"],
        "--truth",
        drive["truth"],
        "--seed",
        "3",
        "--checkpoint-every",
        str(CHECKPOINT_EVERY),
        "--checkpoint-min-s",
        "0",
        "-o",
        out,
    ]


def _stopped_at(drive: dict[str, Path], out: Path, at_least: int) -> subprocess.Popen[bytes]:
    """A ``vizloc localize -o out`` process held with SIGSTOP once its checkpoint is at step
    ``at_least`` or later (the caller continues or kills it)."""
    proc = interruptible_popen(
        [sys.executable, "-m", "vizloc.cli.main", *map(str, _localize_args(drive, out))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    store = partial_dir(out) / "store"
    deadline = time.monotonic() + 120
    # the run is let go in 5 ms slices and held (SIGSTOP) while its checkpoint is read, so that
    # a busy machine cannot let it finish between two looks (it does ~270 steps a second)
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        while True:
            assert proc.poll() is None, "the run ended before it was stopped"
            try:
                ckpt = load_checkpoint(store, STATE_TYPES)
            except Exception:  # a checkpoint being renamed into place: look again
                ckpt = None
            if ckpt is not None and ckpt.steps >= at_least:
                return proc
            assert time.monotonic() < deadline, "no checkpoint appeared"
            os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.005)
            os.kill(proc.pid, signal.SIGSTOP)
    except BaseException:
        proc.kill()
        proc.wait(10)
        raise


def _start_and_stop(drive: dict[str, Path], out: Path, sig: int, at_least: int) -> tuple[int, str]:
    """Start ``vizloc localize -o out``, send ``sig`` once its checkpoint is at step
    ``at_least`` or later; the process's exit status and standard error."""
    proc = _stopped_at(drive, out, at_least)
    try:
        os.kill(proc.pid, sig)
        os.kill(proc.pid, signal.SIGCONT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.stderr is not None
    with proc.stderr:
        return proc.returncode, proc.stderr.read().decode()


@pytest.fixture(scope="module")
def uninterrupted(drive: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    r = _vizloc(*_localize_args(drive, out))
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def killed(drive: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder name of a ``vizloc localize`` killed with SIGKILL after step 20
    (its partial folder holds the store and checkpoint); copy it before changing it."""
    out = tmp_path_factory.mktemp("killed") / "run"
    code, _ = _start_and_stop(drive, out, signal.SIGKILL, 2 * CHECKPOINT_EVERY)
    assert code == -signal.SIGKILL
    assert partial_dir(out).is_dir() and not out.exists()
    return out


def _copy_interrupted(killed: Path, dest_parent: Path) -> Path:
    dest_parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(partial_dir(killed), partial_dir(dest_parent / killed.name))
    return dest_parent / killed.name


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_a_killed_localize_resumes_to_the_uninterrupted_steps_byte_for_byte(
    killed: Path, uninterrupted: Path, tmp_path: Path
) -> None:
    run = _copy_interrupted(killed, tmp_path)
    store_dir = partial_dir(run) / "store"
    with RunStore.open(store_dir) as st:
        stored = len(st)
    ckpt = load_checkpoint(store_dir, STATE_TYPES)
    assert ckpt is not None and ckpt.steps % CHECKPOINT_EVERY == 0
    with RunStore.open(uninterrupted / "store") as ref:
        total = len(ref)
    assert 2 * CHECKPOINT_EVERY <= ckpt.steps <= stored < total == 275
    # the steps after the checkpoint are computed again
    r = _vizloc("resume", run)
    assert r.returncode == 0, r.stderr
    assert f"at step {ckpt.steps} (checkpoint)" in r.stderr and "275 frames" in r.stderr
    assert not partial_dir(run).exists()
    for name in (DATA_NAME, INDEX_NAME):
        assert (run / "store" / name).read_bytes() == (uninterrupted / "store" / name).read_bytes()
    for name in ("trajectory.csv", "trajectory.tum"):
        assert (run / name).read_bytes() == (uninterrupted / name).read_bytes(), name
    assert (run / "report.html").is_file()
    with RunStore.open(run / "store") as st:
        assert st.meta["status"] == "done" and st.meta["steps"] == 275
        st.check(finished=True)
    # once finished there is nothing to resume, and nothing changes
    before = _tree_bytes(run)
    again = _vizloc("resume", run)
    assert again.returncode == 2
    assert f"cannot resume {run}: the run is finished" in again.stderr
    assert _tree_bytes(run) == before


def test_ctrl_c_checkpoints_where_it_stopped_and_resume_recomputes_nothing(
    drive: dict[str, Path], uninterrupted: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    code, err = _start_and_stop(drive, out, signal.SIGINT, CHECKPOINT_EVERY)
    assert code == 130, err
    store_dir = partial_dir(out) / "store"
    with RunStore.open(store_dir) as st:
        stored = len(st)
        assert st.meta["status"] == "interrupted" and st.meta["steps"] == stored
    ckpt = load_checkpoint(store_dir, STATE_TYPES)
    assert ckpt is not None and ckpt.steps == stored < 275  # exactly where it stopped
    assert f"interrupted after {stored} steps; `vizloc resume {out}` goes on" in err
    # a second localize of the same folder points at the interrupted run, and keeps it
    before = _tree_bytes(partial_dir(out))
    r = _vizloc(*_localize_args(drive, out))
    assert r.returncode == 2 and "vizloc resume" in r.stderr and str(out) in r.stderr
    assert _tree_bytes(partial_dir(out)) == before
    r = _vizloc("resume", partial_dir(out))  # the partial folder itself is accepted too
    assert r.returncode == 0, r.stderr
    assert f"at step {stored} (checkpoint)" in r.stderr
    assert (out / "store" / DATA_NAME).read_bytes() == (
        uninterrupted / "store" / DATA_NAME
    ).read_bytes()


def test_resume_refuses_what_it_cannot_resume_naming_the_folder_and_changes_nothing(
    killed: Path, uninterrupted: Path, tmp_path: Path
) -> None:
    plain = tmp_path / "photos"
    plain.mkdir()
    (plain / "a.txt").write_text("not a run")
    cases: list[tuple[Path, Path, str]] = [
        (tmp_path / "missing", tmp_path, "no such run folder"),
        (plain, plain, "not a vizloc run folder"),
        (uninterrupted, uninterrupted, "the run is finished (status done)"),
    ]
    # garbage in the middle of the data: the checksum of that step fails
    torn = _copy_interrupted(killed, tmp_path / "garbage")
    data = partial_dir(torn) / "store" / DATA_NAME
    with open(data, "r+b") as fh:
        fh.seek(data.stat().st_size // 3)
        fh.write(b"\xa5" * 64)
    cases.append((torn, partial_dir(torn), "checksum mismatch"))
    # metadata that is not JSON
    bad_meta = _copy_interrupted(killed, tmp_path / "meta")
    (partial_dir(bad_meta) / "store" / META_NAME).write_text("{not json")
    cases.append((bad_meta, partial_dir(bad_meta), "corrupt run metadata"))
    # an index whose entries do not follow each other
    bad_index = _copy_interrupted(killed, tmp_path / "index")
    idx = partial_dir(bad_index) / "store" / INDEX_NAME
    raw = bytearray(idx.read_bytes())
    raw[24 * 5 : 24 * 5 + 8] = (10**6).to_bytes(8, "little")  # entry 5's offset
    idx.write_bytes(bytes(raw))
    cases.append((bad_index, partial_dir(bad_index), "index entry 5 does not follow"))
    for run, folder, reason in cases:
        before = _tree_bytes(folder) if folder.exists() else None
        r = _vizloc("resume", run)
        assert r.returncode == 2, (run, r.stderr)
        assert r.stderr.startswith(f"vizloc: error: cannot resume {run}: "), r.stderr
        assert reason in r.stderr, (reason, r.stderr)
        assert "Traceback" not in r.stderr
        if before is not None:
            assert _tree_bytes(folder) == before, run
        assert not (run.exists() and run != folder and run != uninterrupted and run != plain)


def test_a_run_another_process_is_computing_is_refused_and_left_alone(
    drive: dict[str, Path], uninterrupted: Path, tmp_path: Path
) -> None:
    """While ``vizloc localize`` computes in its partial folder (held still here with SIGSTOP),
    ``vizloc resume`` of that run is refused and changes nothing; the first process then
    finishes to the uninterrupted bytes."""
    out = tmp_path / "run"
    proc = _stopped_at(drive, out, CHECKPOINT_EVERY)
    try:
        partial = partial_dir(out)
        before = _tree_bytes(partial)
        for target in (out, partial):
            r = _vizloc("resume", target)
            assert r.returncode == 2, r.stderr
            assert "being computed by another process right now" in r.stderr, r.stderr
            assert _tree_bytes(partial) == before  # the second process touched nothing
        os.kill(proc.pid, signal.SIGCONT)
        assert proc.wait(120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        assert proc.stderr is not None
        proc.stderr.close()
    for name in (DATA_NAME, INDEX_NAME):
        assert (out / "store" / name).read_bytes() == (uninterrupted / "store" / name).read_bytes()
    # and once the first process has died without finishing, the lock is gone with it
    dead = tmp_path / "dead"
    code, _ = _start_and_stop(drive, dead, signal.SIGKILL, CHECKPOINT_EVERY)
    assert code == -signal.SIGKILL
    r = _vizloc("resume", dead)
    assert r.returncode == 0, r.stderr
