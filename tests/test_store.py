"""RunStore: append-only record, O(1) random access, consistent after a crash."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vizloc.errors import InputError, VizlocError
from vizloc.run.store import DATA_NAME, INDEX_NAME, RunStore


def _record(k: int) -> dict:
    rng = np.random.default_rng(k)
    return {
        "step": k,
        "t_s": k * 0.1,
        "converged": k > 3,
        "error": None if k % 2 else float(k),
        "particles": rng.random((100, 2)).astype(np.float32),
        "idx": np.arange(k, dtype=np.int32),
        "grid": np.full((40, 40), k, dtype=np.int8),
    }


def test_records_round_trip_with_scalars_arrays_and_compression(tmp_path):
    with RunStore.create(tmp_path / "run", {"kind": "visual", "n": 3}) as store:
        for k in range(6):
            assert store.append(_record(k), compress=("grid",)) == k
    store = RunStore.open(tmp_path / "run")
    assert len(store) == 6
    assert store.meta == {"kind": "visual", "n": 3}
    for k in (5, 0, 3, -1):
        got = store.read(k)
        want = _record(k % 6)
        assert got["step"] == want["step"] and got["error"] == want["error"]
        np.testing.assert_array_equal(got["particles"], want["particles"])
        np.testing.assert_array_equal(got["grid"], want["grid"])
        assert got["idx"].dtype == np.int32 and got["idx"].shape == (k % 6,)
        assert not got["particles"].flags.writeable
    with pytest.raises(IndexError):
        store.read(6)


def test_create_refuses_a_non_empty_folder_and_open_a_non_store(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("x")
    with pytest.raises(VizlocError, match="not empty"):
        RunStore.create(tmp_path / "x", {})
    with pytest.raises(InputError, match=r"meta\.json is missing"):
        RunStore.open(tmp_path / "x")


def test_torn_tail_after_a_crash_is_dropped_and_appending_goes_on(tmp_path):
    path = tmp_path / "run"
    with RunStore.create(path, {}) as store:
        for k in range(5):
            store.append(_record(k))
    # Simulate a crash mid-append: half a record in the data file and half an index entry.
    with open(path / DATA_NAME, "ab") as fh:
        fh.write(b"VZR1garbage")
    with open(path / INDEX_NAME, "ab") as fh:
        fh.write(b"\x01\x02\x03")
    assert len(RunStore.open(path)) == 5
    # A full index entry whose record bytes were corrupted is dropped too.
    size = os.path.getsize(path / DATA_NAME)
    with open(path / DATA_NAME, "r+b") as fh:
        fh.seek(size - 20)
        fh.write(b"\xff" * 8)
    store = RunStore.open(path, writable=True)
    assert len(store) == 4
    store.append(_record(99))
    store.close()
    again = RunStore.open(path)
    assert len(again) == 5
    assert again.read(4)["step"] == 99
    assert again.read(3)["step"] == 3


def test_store_written_by_a_killed_process_reads_every_complete_step(tmp_path):
    path = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import os, numpy as np
        from vizloc.run.store import RunStore
        s = RunStore.create({str(path)!r}, {{"kind": "test"}})
        for k in range(200):
            s.append({{"step": k, "a": np.full(5000, k, dtype=np.float32)}})
            if k == 120:
                os.kill(os.getpid(), 9)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], check=False)
    assert proc.returncode == -9
    store = RunStore.open(path)
    assert len(store) == 121
    for k in (0, 60, 120):
        rec = store.read(k)
        assert rec["step"] == k and float(rec["a"][0]) == k


def test_reader_sees_steps_appended_after_it_opened(tmp_path):
    writer = RunStore.create(tmp_path / "run", {})
    writer.append(_record(0))
    reader = RunStore.open(tmp_path / "run")
    assert len(reader) == 1
    writer.append(_record(1))
    assert len(reader) == 2
    assert reader.read(1)["step"] == 1


def test_update_meta_rewrites_json_atomically(tmp_path):
    store = RunStore.create(tmp_path / "run", {"status": "running"})
    store.update_meta(status="done", frames=3)
    data = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert data == {"status": "done", "frames": 3}
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.startswith(".")]


def test_reading_a_corrupt_record_in_the_middle_names_the_step(tmp_path):
    path = tmp_path / "run"
    with RunStore.create(path, {}) as store:
        for k in range(3):
            store.append(_record(k))
    with open(path / DATA_NAME, "r+b") as fh:
        fh.seek(40)
        fh.write(b"\x00" * 4)
    with pytest.raises(InputError, match="step 0 is corrupt"):
        RunStore.open(path).read(0)


def test_reading_selected_fields_skips_the_other_arrays(tmp_path):
    with RunStore.create(tmp_path / "run", {}) as store:
        store.append(_record(4), compress=("grid",))
    rec = RunStore.open(tmp_path / "run").read(0, fields=("idx",))
    assert rec["step"] == 4 and rec["converged"] is True
    assert "particles" not in rec and "grid" not in rec
    np.testing.assert_array_equal(rec["idx"], np.arange(4))
