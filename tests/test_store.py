"""RunStore: append-only record, O(1) random access, consistent after a crash."""

import errno
import json
import os
import struct
import subprocess
import sys
import textwrap
import zlib

import numpy as np
import pytest

from vizloc.errors import InputError, VizlocError
from vizloc.run.store import DATA_NAME, INDEX_NAME, RunStore, StoreCorrupt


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


def test_closing_a_store_twice_closes_no_other_descriptor(tmp_path):
    # A second close must not close what the first one's numbers are now: standard output
    # here (kept aside and put back, so that pytest's capture survives a store that does).
    saved = os.dup(1)
    try:
        before = os.fstat(1)
        s = RunStore.create(tmp_path / "run", {"kind": "test"})
        s.append({"step": 0})
        s.close()
        s.close()
        after = os.fstat(1)  # OSError (EBADF) had the store closed it
        assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
        with pytest.raises(OSError) as info:
            s.read(0)  # a closed store, not another file
        assert info.value.errno == errno.EBADF
    finally:
        os.dup2(saved, 1)
        os.close(saved)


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


# --------------------------------------------------------------------------- check, truncate
def _store_of(tmp_path, n: int, **meta) -> RunStore:
    store = RunStore.create(tmp_path / "run", {"kind": "visual", **meta})
    for k in range(n):
        store.append(_record(k))
    return store


def _reason(path, **kw) -> str:
    with RunStore.open(path) as st, pytest.raises(StoreCorrupt) as err:
        st.check(**kw)
    return err.value.reason


def test_check_passes_an_intact_store_and_an_empty_one(tmp_path):
    with _store_of(tmp_path, 6, steps=6) as st:
        st.check(expected_steps=6, finished=True)
        st.check(expected_steps=0)
    with RunStore.create(tmp_path / "empty", {"kind": "visual"}) as empty:
        empty.check(expected_steps=0, finished=True)


def test_check_refuses_fewer_steps_than_stored_or_finished_with(tmp_path):
    _store_of(tmp_path, 6, steps=8).close()
    path = tmp_path / "run"
    assert _reason(path, expected_steps=7) == "6 readable steps, 7 were stored"
    assert _reason(path, finished=True) == "6 readable steps, the run finished with 8"
    with RunStore.open(path) as st:
        st.check(expected_steps=6)  # not finished: the metadata's count is not asked for


def test_check_refuses_a_torn_tail_only_in_a_finished_run(tmp_path):
    _store_of(tmp_path, 6, steps=5).close()
    path = tmp_path / "run"
    with open(path / INDEX_NAME, "ab") as fh:
        fh.write(b"\x01" * 10)  # half an index entry: a crash's mark
    with RunStore.open(path) as st:
        assert len(st) == 6 and st.torn == 1
        st.check(expected_steps=6)
    assert _reason(path, finished=True) == "the finished run has 1 torn index entries"


def test_check_finds_index_entries_out_of_order_and_a_short_data_file(tmp_path):
    _store_of(tmp_path, 5).close()
    path = tmp_path / "run"
    index = bytearray((path / INDEX_NAME).read_bytes())
    good = bytes(index)
    # entry 3 pointing 8 bytes further than where entry 2 ends
    off = struct.unpack_from("<Q", index, 3 * 24)[0]
    struct.pack_into("<Q", index, 3 * 24, off + 8)
    (path / INDEX_NAME).write_bytes(bytes(index))
    assert _reason(path) == "index entry 3 does not follow the one before"
    index = bytearray(good)
    struct.pack_into("<Q", index, 0, 4)  # the first record does not start at 0
    (path / INDEX_NAME).write_bytes(bytes(index))
    assert _reason(path) == "index entry 0 does not follow the one before"
    (path / INDEX_NAME).write_bytes(good)
    data = (path / DATA_NAME).read_bytes()
    with RunStore.open(path) as st:  # a reader opened before the data file was cut
        os.truncate(path / DATA_NAME, len(data) - 1)
        with pytest.raises(StoreCorrupt) as err:
            st.check()
    assert err.value.reason == "the data file is shorter than its index"


def test_check_reads_the_first_and_the_last_record(tmp_path):
    _store_of(tmp_path, 5, steps=5).close()
    path = tmp_path / "run"
    with RunStore.open(path) as st:
        first, last = st._entry(0)[0], st._entry(4)[0]
    clean = (path / DATA_NAME).read_bytes()
    data = bytearray(clean)
    data[first + 3] ^= 0xFF
    (path / DATA_NAME).write_bytes(bytes(data))
    assert _reason(path) == "step 0 is corrupt (checksum mismatch)"
    # a bad last record reads as a torn tail: fine while interrupted, damage once finished
    data = bytearray(clean)
    data[last + 3] ^= 0xFF
    (path / DATA_NAME).write_bytes(bytes(data))
    with RunStore.open(path) as st:
        assert len(st) == 4
        st.check(expected_steps=4)
    assert _reason(path, finished=True) == "the finished run has 1 torn index entries"
    (path / DATA_NAME).write_bytes(clean)
    with RunStore.open(path) as st:
        st.check(expected_steps=5, finished=True)


def test_truncate_keeps_the_first_steps_and_appending_goes_on_after_them(tmp_path):
    with _store_of(tmp_path, 6) as st:
        size_at_4 = st._entry(3)[0] + st._entry(3)[1]
        st.truncate(4)
        assert len(st) == 4
        assert os.path.getsize(tmp_path / "run" / DATA_NAME) == size_at_4
        assert os.path.getsize(tmp_path / "run" / INDEX_NAME) == 4 * 24
        assert st.append(_record(9)) == 4
        assert st.read(4)["step"] == 9 and st.read(3)["step"] == 3
        st.check()
        with pytest.raises(IndexError, match="cannot truncate 5 steps to 6"):
            st.truncate(6)
        with pytest.raises(IndexError):
            st.truncate(-1)
        st.truncate(0)
        assert len(st) == 0 and os.path.getsize(tmp_path / "run" / DATA_NAME) == 0
    with RunStore.open(tmp_path / "run") as ro, pytest.raises(VizlocError, match="read-only"):
        ro.truncate(0)


def test_read_field_and_reload_meta(tmp_path):
    with _store_of(tmp_path, 4) as st:
        assert st.read_field("step") == [0, 1, 2, 3]
        assert st.read_field("error", range(1, 3)) == [None, 2.0]
        with RunStore.open(tmp_path / "run") as other:
            st.update_meta(status="done", steps=4)
            assert other.meta.get("status") is None
            assert other.reload_meta()["status"] == "done" and other.meta["steps"] == 4


def test_every_refusal_names_the_file_it_is_about(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(InputError) as err:
        RunStore.open(tmp_path / "x")
    assert err.value.path == str(tmp_path / "x") and err.value.reason == (
        "not a run store: meta.json is missing"
    )
    _store_of(tmp_path, 3, steps=4).close()
    path = tmp_path / "run"
    meta = (path / "meta.json").read_bytes()
    for text, reason in ((b"[1, 2]", "corrupt run metadata: not a JSON object"), (b"{", None)):
        (path / "meta.json").write_bytes(text)
        with pytest.raises(InputError) as err:
            RunStore.open(path)
        assert err.value.path == str(path / "meta.json")
        if reason is None:  # the JSON error follows
            assert err.value.reason.startswith("corrupt run metadata: Expecting")
        else:
            assert err.value.reason == reason
    (path / "meta.json").write_bytes(meta)
    with RunStore.open(path) as st:
        with pytest.raises(StoreCorrupt) as err:
            st.check(finished=True)
        assert err.value.path == str(path)
        with pytest.raises(StoreCorrupt) as err:
            st.check(expected_steps=9)
        assert err.value.path == str(path)
        with pytest.raises(IndexError, match=r"^step 3 out of range \(run has 3 steps\)$"):
            st.read(3)
        with pytest.raises(IndexError, match=r"^step -1 out of range"):
            st.read(-4)
    data = bytearray((path / DATA_NAME).read_bytes())
    data[3] ^= 0xFF
    (path / DATA_NAME).write_bytes(bytes(data))
    with RunStore.open(path) as st, pytest.raises(StoreCorrupt) as err:
        st.read(0)
    assert err.value.path == str(path / DATA_NAME)


def test_check_names_the_index_or_the_data_file(tmp_path):
    _store_of(tmp_path, 3).close()
    path = tmp_path / "run"
    index = bytearray((path / INDEX_NAME).read_bytes())
    struct.pack_into("<Q", index, 0, 4)
    (path / INDEX_NAME).write_bytes(bytes(index))
    with RunStore.open(path) as st, pytest.raises(StoreCorrupt) as err:
        st.check()
    assert err.value.path == str(path / INDEX_NAME)
    struct.pack_into("<Q", index, 0, 0)
    (path / INDEX_NAME).write_bytes(bytes(index))
    with RunStore.open(path) as st:
        os.truncate(path / DATA_NAME, os.path.getsize(path / DATA_NAME) - 1)
        with pytest.raises(StoreCorrupt) as err:
            st.check()
    assert err.value.path == str(path / DATA_NAME)


def test_a_store_whose_only_record_is_torn_opens_empty_and_cut_back(tmp_path):
    _store_of(tmp_path, 1).close()
    path = tmp_path / "run"
    size = os.path.getsize(path / DATA_NAME)
    os.truncate(path / DATA_NAME, size - 5)  # the one record was not written out
    with RunStore.open(path, writable=True) as st:
        assert len(st) == 0
        assert os.path.getsize(path / DATA_NAME) == 0
        assert os.path.getsize(path / INDEX_NAME) == 0
        assert st.append(_record(0)) == 0
    with RunStore.open(path) as st:
        assert len(st) == 1 and st.read(0)["step"] == 0


def test_create_makes_missing_parents_and_takes_an_empty_folder(tmp_path):
    with RunStore.create(tmp_path / "a" / "b" / "run", {"kind": "visual"}) as st:
        assert len(st) == 0
    (tmp_path / "empty").mkdir()
    with RunStore.create(tmp_path / "empty", {"kind": "visual"}) as st:
        st.append(_record(0))
        st.truncate(1)  # to its own length: nothing changes
        assert len(st) == 1 and st.read(0)["step"] == 0


def test_the_record_layout_is_pinned_byte_for_byte():
    """The layout the byte-identical checks rest on: magic, header length, JSON header
    (numpy scalars as numbers), arrays 8-byte aligned, compressed ones with zlib level 1."""
    from vizloc.run.store import MAGIC, decode_record, encode_record

    a = np.arange(3, dtype=np.int16)
    g = np.zeros((20, 20), dtype=np.int8)
    buf = encode_record({"k": np.int64(7), "a": a, "g": g}, compress=["g"])
    header = (
        b'{"s": {"k": 7}, "a": [["a", "<i2", [3], 6, false], ["g", "|i1", [20, 20], '
        + str(len(zlib.compress(g.tobytes(), 1))).encode()
        + b", true]]}"
    )
    head = MAGIC + struct.pack("<I", len(header)) + header
    pad1 = b"\0" * ((-len(head)) % 8)
    pos = len(head) + len(pad1) + 6
    expected = head + pad1 + a.tobytes() + b"\0" * ((-pos) % 8) + zlib.compress(g.tobytes(), 1)
    assert buf == expected
    out = decode_record(buf)
    assert out["k"] == 7 and not out["a"].flags.writeable and not out["g"].flags.writeable
    np.testing.assert_array_equal(out["g"], g)
    with pytest.raises(VizlocError, match=r"^not a vizloc step record \(bad magic\)$"):
        decode_record(b"XXXX" + buf[4:])
    with pytest.raises(VizlocError, match=r"^record field 'o': object arrays cannot be stored$"):
        encode_record({"o": np.array([None, 1], dtype=object)})


def test_meta_json_is_written_sorted_with_one_space_indent(tmp_path):
    with RunStore.create(tmp_path / "run", {"b": np.float32(0.5), "a": tmp_path}) as st:
        st.update_meta(c=np.arange(2))
    text = (tmp_path / "run" / "meta.json").read_text(encoding="utf-8")
    assert text == json.dumps({"a": str(tmp_path), "b": 0.5, "c": [0, 1]}, indent=1, sort_keys=True)


def test_a_store_opened_to_read_refuses_writes_and_cannot_write(tmp_path):
    _store_of(tmp_path, 2).close()
    before = (tmp_path / "run" / DATA_NAME).read_bytes()
    with RunStore.open(tmp_path / "run") as st:
        with pytest.raises(VizlocError, match=r"run store is open read-only$"):
            st.append(_record(5))
        with pytest.raises(OSError):  # the descriptors themselves are read-only
            os.write(st._data_fd, b"x")
    assert (tmp_path / "run" / DATA_NAME).read_bytes() == before


def test_the_torn_tail_of_a_finished_run_is_refused_naming_the_run_folder(tmp_path):
    _store_of(tmp_path, 2, steps=2).close()
    path = tmp_path / "run"
    with open(path / INDEX_NAME, "ab") as fh:
        fh.write(b"\x01" * 10)
    with RunStore.open(path) as st, pytest.raises(StoreCorrupt) as err:
        st.check(finished=True)
    assert err.value.path == str(path)


def test_numpy_values_paths_and_nested_scalars_are_stored_as_json(tmp_path):
    from pathlib import Path

    rec = {"where": Path("/data/q"), "ids": [np.int64(3), np.float32(0.5)], "m": {"k": np.bool_(1)}}
    meta = {"inputs": Path("/data/q"), "grid": np.arange(3), "seed": np.int64(7)}
    with RunStore.create(tmp_path / "run", meta) as store:
        store.append({**rec, "arr": np.zeros(2)})
    with RunStore.open(tmp_path / "run") as store:
        got = store.read(0)
        assert (got["where"], got["ids"], got["m"]) == ("/data/q", [3, 0.5], {"k": True})
        assert store.meta == {"inputs": "/data/q", "grid": [0, 1, 2], "seed": 7}
    for value in (object(), {1, 2}):
        with pytest.raises(TypeError, match=f"^not JSON serialisable: {type(value).__name__}$"):
            store_path = tmp_path / f"bad-{type(value).__name__}"
            RunStore.create(store_path, {}).append({"x": [value]})


def _packed(raw: bytes) -> dict:
    (hlen,) = struct.unpack_from("<I", raw, 4)
    return {a[0]: a[4] for a in json.loads(raw[8 : 8 + hlen])["a"]}


def test_append_compresses_exactly_the_arrays_asked_for(tmp_path):
    with RunStore.create(tmp_path / "run", {}) as store:
        store.append(_record(4), compress=("grid",))
        store.append(_record(4))
        assert _packed(store.read_raw(0)) == {"particles": False, "idx": False, "grid": True}
        assert not any(_packed(store.read_raw(1)).values())
        assert len(store.read_raw(0)) < len(store.read_raw(1)) - 1000
        np.testing.assert_array_equal(store.read(0)["grid"], store.read(1)["grid"])


def test_a_short_write_is_an_error_naming_the_data_file(tmp_path):
    """A file size limit (``RLIMIT_FSIZE``, SIGXFSZ ignored) makes ``pwrite`` write part of it."""
    import resource
    import signal

    path = tmp_path / "run"
    with RunStore.create(path, {}) as store:
        store.append({"a": np.zeros(100)})
        first = len(store.read_raw(0))
        old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
        old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1500, old_limit[1]))
        try:
            with pytest.raises(OSError) as err:
                store.append({"a": np.ones(200)})
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
            signal.signal(signal.SIGXFSZ, old_handler)
        assert (
            str(err.value) == f"{path / DATA_NAME}: short write ({1500 - first} of {first + 800})"
        )
    with RunStore.open(path) as store:
        assert len(store) == 1  # the partial record has no index entry


def test_sync_and_disk_bytes_on_an_open_store_and_a_closed_one_refuses_reads(tmp_path):
    store = _store_of(tmp_path, 3)
    assert store.torn == 0  # a new store dropped nothing
    store.sync()
    path = tmp_path / "run"
    sizes = sum(os.path.getsize(path / n) for n in ("meta.json", DATA_NAME, INDEX_NAME))
    assert store.disk_bytes() == sizes and sizes > 3 * 24
    reader = RunStore.open(path)
    store.close()
    reader.close()
    reader.close()  # closing twice is harmless
    for closed in (store, reader):  # its descriptors are gone, never another file's
        with pytest.raises(OSError) as err:
            closed.read_raw(0)
        assert err.value.errno == errno.EBADF
    with pytest.raises(OSError):
        len(reader)


def test_an_index_entry_past_the_end_is_an_index_error_naming_it(tmp_path):
    with _store_of(tmp_path, 2) as store, pytest.raises(IndexError) as err:
        store._entry(2)
    assert err.value.args == (2,)
