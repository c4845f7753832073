"""Checkpoints and resume: a run cut at step k and resumed equals the uninterrupted run exactly."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import textwrap
import zlib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vizloc.errors import InputError
from vizloc.io.sources import open_source
from vizloc.route.engine import (
    LocalizeConfig,
    Step,
    initial_checkpoint,
    localize,
    localize_steps,
    make_context,
    run_fingerprint,
)
from vizloc.route.filter import FilterState
from vizloc.route.run import STATE_TYPES, VisualRun, run_meta
from vizloc.route.truth import IndexTruth
from vizloc.run.checkpoint import (
    CHECKPOINT_NAME,
    Checkpoint,
    decode_checkpoint,
    encode_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from vizloc.run.resume import open_for_resume
from vizloc.run.store import RunStore


@pytest.fixture(scope="module")
def query(route_folders) -> Path:
    return route_folders[1]


@pytest.fixture(scope="module")
def ctx(route_map):
    # stride 2 and a late start: the resumed source must be re-seeked on the same grid
    cfg = LocalizeConfig(start=3, stride=2)
    return make_context(route_map, cfg, IndexTruth(route_map, tolerance=2.0))


def assert_steps_equal(a: Step, b: Step) -> None:
    for f in fields(Step):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f"step {a.step}: {f.name}")
        else:
            assert x == y, f"step {a.step}: {f.name}: {x!r} != {y!r}"


def test_checkpoint_round_trips_every_float_and_the_rng_position(
    ctx, query, tmp_path: Path
) -> None:
    start = initial_checkpoint(ctx, seed=5)
    with open_source(query) as src:
        gen = localize_steps(ctx, src, start)
        for _ in range(30):
            _, ckpt = next(gen)
        gen.close()
    assert ckpt.state.converged  # the subset scoring (an RNG draw) is in play
    save_checkpoint(tmp_path, ckpt, STATE_TYPES, "key-1")
    again = load_checkpoint(tmp_path, STATE_TYPES, "key-1")
    assert again is not None and again.steps == 30 and again.next_frame == 3 + 2 * 30
    for f in fields(FilterState):
        x, y = getattr(ckpt.state, f.name), getattr(again.state, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y
    a, b = ckpt.make_rng(), again.make_rng()
    np.testing.assert_array_equal(a.random(1000), b.random(1000))
    with pytest.raises(InputError, match="another run configuration"):
        load_checkpoint(tmp_path, STATE_TYPES, "key-2")
    assert load_checkpoint(tmp_path / "nowhere", STATE_TYPES) is None


def test_damaged_checkpoint_bytes_are_refused_with_a_reason(ctx) -> None:
    data = encode_checkpoint(initial_checkpoint(ctx, 0), STATE_TYPES, "k")
    with pytest.raises(InputError, match="bad magic"):
        decode_checkpoint(b"XXXX" + data[4:], STATE_TYPES)
    flipped = bytearray(data)
    flipped[-3] ^= 0xFF
    with pytest.raises(InputError, match="checksum mismatch"):
        decode_checkpoint(bytes(flipped), STATE_TYPES)
    with pytest.raises(InputError, match="bad magic"):
        decode_checkpoint(data[:5], STATE_TYPES)


@pytest.mark.parametrize("cut", [1, 17, 41])
def test_run_cut_at_step_k_and_resumed_equals_the_uninterrupted_run(ctx, query, cut: int) -> None:
    full = list(localize(ctx, query, seed=11))
    assert len(full) == len(range(3, 120, 2))
    with open_source(query) as src:
        gen = localize_steps(ctx, src, initial_checkpoint(ctx, 11))
        head = [next(gen) for _ in range(cut)]
        gen.close()  # the "crash": the generator and its prefetch thread are gone
    ckpt = head[-1][1]
    # what survives a crash is the file: resume from its bytes, not the live object
    restored, _ = decode_checkpoint(encode_checkpoint(ckpt, STATE_TYPES), STATE_TYPES)
    tail = list(localize(ctx, query, seed=11, resume=restored))
    resumed = [s for s, _ in head] + tail
    assert len(resumed) == len(full)
    for a, b in zip(full, resumed, strict=True):
        assert_steps_equal(a, b)


def test_another_seed_from_the_same_checkpoint_step_differs(ctx, query) -> None:
    # the comparison above can fail: a resume with the wrong RNG state gives other steps
    full = list(localize(ctx, query, seed=11))
    with open_source(query) as src:
        gen = localize_steps(ctx, src, initial_checkpoint(ctx, 11))
        ckpt = [next(gen) for _ in range(10)][-1][1]
        gen.close()
    wrong = replace(ckpt, rng_state=dict(np.random.default_rng(99).bit_generator.state))
    tail = list(localize(ctx, query, seed=11, resume=wrong))
    assert any(
        not np.array_equal(a.particles, b.particles) for a, b in zip(full[10:], tail, strict=True)
    )


def test_fingerprint_changes_with_the_seed_and_the_configuration(route_map, ctx) -> None:
    other = make_context(route_map, replace(ctx.cfg, stride=1), ctx.truth)
    assert run_fingerprint(ctx, 1) == run_fingerprint(ctx, 1)
    assert run_fingerprint(ctx, 1) != run_fingerprint(ctx, 2)
    assert run_fingerprint(ctx, 1) != run_fingerprint(other, 1)


def test_a_store_killed_mid_run_resumes_from_its_checkpoint_to_identical_steps(
    ctx, query, route_map, tmp_path: Path
) -> None:
    """A real process writes the store and a checkpoint every 7 steps, then is killed -9."""
    store_dir = tmp_path / "store"
    script = textwrap.dedent(
        f"""
        import os
        from vizloc.route.engine import LocalizeConfig, initial_checkpoint, localize_steps
        from vizloc.route.truth import IndexTruth
        from vizloc.route.engine import make_context, run_fingerprint
        from vizloc.run.checkpoint import save_checkpoint
        from vizloc.route.keyframes import load_map
        from vizloc.route.run import STATE_TYPES, run_meta
        from vizloc.io.sources import open_source
        from vizloc.run.store import RunStore
        kmap = load_map({str(route_map.path)!r})
        ctx = make_context(kmap, LocalizeConfig(start=3, stride=2), IndexTruth(kmap, tolerance=2.0))
        store = RunStore.create({str(store_dir)!r}, run_meta(ctx, {str(query)!r}, 4, kmap.path))
        key = run_fingerprint(ctx, 4)
        with open_source({str(query)!r}) as src:
            for step, ckpt in localize_steps(ctx, src, initial_checkpoint(ctx, 4)):
                store.append(step.to_record())
                if ckpt.steps % 7 == 0:
                    save_checkpoint(store.path, ckpt, STATE_TYPES, key, fsync=False)
                if ckpt.steps == 25:
                    os.kill(os.getpid(), 9)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], check=False)
    assert proc.returncode == -9
    assert (store_dir / CHECKPOINT_NAME).is_file()
    store, ckpt, why = open_for_resume(store_dir, VisualRun.from_context(ctx, query, 4))
    assert (ckpt.steps, why, len(store)) == (21, "checkpoint", 21)  # steps 21..24 cut back
    with store, open_source(query) as src:
        for step, _ in localize_steps(ctx, src, ckpt):
            store.append(step.to_record())
    full = list(localize(ctx, query, seed=4))
    with RunStore.open(store_dir) as again:
        assert len(again) == len(full)
        for k, want in enumerate(full):
            assert_steps_equal(Step.from_record(again.read(k)), want)
    # a checkpoint of another seed is refused; a missing one starts again from step 0
    with pytest.raises(InputError, match="another run configuration"):
        open_for_resume(store_dir, VisualRun.from_context(ctx, query, 5))
    (store_dir / CHECKPOINT_NAME).unlink()
    store, ckpt, why = open_for_resume(store_dir, VisualRun.from_context(ctx, query, 4))
    with store:
        assert (ckpt.steps, len(store)) == (0, 0) and "from step 0" in why


def test_open_for_resume_ignores_a_checkpoint_ahead_of_the_store(
    ctx, query, route_map, tmp_path
) -> None:
    store = RunStore.create(tmp_path / "s", run_meta(ctx, query, 0, route_map.path))
    with store, open_source(query) as src:
        gen = localize_steps(ctx, src, initial_checkpoint(ctx, 0))
        for _ in range(5):
            step, ckpt = next(gen)
            store.append(step.to_record())
        gen.close()
        ahead = Checkpoint(9, ckpt.next_frame + 8, ckpt.state, ckpt.rng_state)
        save_checkpoint(store.path, ahead, STATE_TYPES, run_fingerprint(ctx, 0))
    store, got, why = open_for_resume(tmp_path / "s", VisualRun.from_context(ctx, query, 0))
    with store:
        assert got.steps == 0 and "ahead" in why and len(store) == 0


def test_truncate_cuts_a_store_back_and_a_reader_follows(tmp_path: Path) -> None:
    store = RunStore.create(tmp_path / "s", {"kind": "test"})
    for k in range(10):
        store.append({"step": k, "a": np.full(100, k, dtype=np.float32)})
    reader = RunStore.open(tmp_path / "s")
    assert len(reader) == 10
    store.truncate(4)
    assert len(store) == 4 and len(reader) == 4
    for k in range(4, 7):
        assert store.append({"step": k, "a": np.full(100, -k, dtype=np.float32)}) == k
    assert len(reader) == 7 and float(reader.read(6)["a"][0]) == -6
    assert float(reader.read(3)["a"][0]) == 3
    with pytest.raises(IndexError):
        store.truncate(8)
    store.close()
    reader.close()
    with RunStore.open(tmp_path / "s") as again:
        again.check(expected_steps=7)
        assert len(again) == 7 and again.torn == 0


# -- the state tree, the file and the history, on a small state of every node kind ----------------
@dataclass(frozen=True)
class Part:
    values: np.ndarray
    count: int


@dataclass(frozen=True)
class Whole:
    part: Part
    pair: tuple
    items: list
    scalar: Any
    grid: np.ndarray
    same: np.ndarray  # the very array of part.values


TYPES = {"Part": Part, "Whole": Whole}


def _whole(seed: int = 0) -> Whole:
    rng = np.random.default_rng(seed)
    values = rng.random(5)
    grid = np.zeros((64, 64), dtype=np.int16)  # 4096 cells, a few known
    grid[3, 4], grid[60, 1] = 7, -2
    return Whole(
        part=Part(values, 3),
        pair=(None, True, "x", 2.5, float("nan")),
        items=[np.int64(4), np.float32(0.5), [1, 2]],
        scalar=float("-inf"),
        grid=grid,
        same=values,
    )


def test_a_state_tree_round_trips_every_node_kind_and_its_shared_arrays() -> None:
    from vizloc.run.checkpoint import pack_tree, unpack_tree

    state = _whole()
    skeleton, arrays = pack_tree(state, TYPES)
    assert skeleton["d"] == "Whole" and skeleton["f"]["part"]["d"] == "Part"
    assert skeleton["f"]["same"] == skeleton["f"]["part"]["f"]["values"] == {"a": 0}
    assert skeleton["f"]["grid"] == {"z": 1, "shape": [64, 64], "dtype": "<i2"}
    assert skeleton["f"]["pair"]["t"][0] == {"v": None} and "l" in skeleton["f"]["items"]
    assert len(arrays) == 3 and arrays[1].dtype == np.int32
    assert arrays[1].tolist() == [3 * 64 + 4, 60 * 64 + 1] and arrays[2].tolist() == [7, -2]
    back = unpack_tree(skeleton, {f"a{i}": a for i, a in enumerate(arrays)}, TYPES)
    assert isinstance(back, Whole) and isinstance(back.part, Part) and back.part.count == 3
    assert back.pair[:4] == (None, True, "x", 2.5) and np.isnan(back.pair[4])
    assert isinstance(back.pair, tuple) and back.items == [4, 0.5, [1, 2]]
    assert isinstance(back.items, list) and isinstance(back.items[2], list)
    assert back.scalar == float("-inf")
    np.testing.assert_array_equal(back.grid, state.grid)
    assert back.grid.dtype == np.int16 and back.grid.shape == (64, 64)
    assert back.same is back.part.values and back.part.values.flags.writeable
    assert back.grid.flags.writeable
    np.testing.assert_array_equal(back.same, state.part.values)


@pytest.mark.parametrize(
    ("shape", "dtype", "known", "sparse"),
    [
        ((4096,), np.uint8, 1023, True),  # fewer than a quarter known
        ((4096,), np.uint8, 1024, False),  # a quarter
        ((4095,), np.int32, 1, False),  # too small to bother
        ((4096,), np.float64, 1, False),  # floats are never sparse
        ((4096,), np.int64, 0, True),
    ],
)
def test_only_big_mostly_zero_integer_arrays_are_stored_sparse(
    shape: tuple, dtype: type, known: int, sparse: bool
) -> None:
    from vizloc.run.checkpoint import pack_tree, unpack_tree

    grid = np.zeros(shape, dtype=dtype)
    grid[:known] = 3
    skeleton, arrays = pack_tree(Part(grid, 0), TYPES)
    node = skeleton["f"]["values"]
    assert ("z" in node) is sparse and len(arrays) == (2 if sparse else 1)
    back = unpack_tree(skeleton, {f"a{i}": a for i, a in enumerate(arrays)}, TYPES)
    np.testing.assert_array_equal(back.values, grid)
    assert back.values.dtype == grid.dtype


def test_an_array_too_long_for_int32_indices_is_stored_whole() -> None:
    # 2**31 + 1 zeros, a broadcast view (no memory): sparse, its last index would overflow
    # int32 (2**31 values would still fit; the bound is kept one below, see the equivalents).
    from vizloc.run.checkpoint import pack_tree

    huge = np.broadcast_to(np.uint8(0), (2**31 + 1,))
    skeleton, arrays = pack_tree(Part(huge, 0), TYPES)
    assert skeleton["f"]["values"] == {"a": 0}
    assert len(arrays) == 1 and arrays[0] is huge


def test_a_state_tree_refuses_what_a_checkpoint_cannot_hold() -> None:
    from vizloc.run.checkpoint import pack_tree, unpack_tree

    with pytest.raises(TypeError, match=r"Whole is not one of the state types \['Part'\]"):
        pack_tree(_whole(), {"Part": Part})
    with pytest.raises(TypeError, match="a checkpoint cannot hold a set"):
        pack_tree(Part(np.zeros(1), {1}), TYPES)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown state type 'Other'"):
        unpack_tree({"d": "Other", "f": {}}, {}, TYPES)
    for bad in ([1], {}, {"a": 0, "b": 1, "c": 2, "d": 3}):
        with pytest.raises(ValueError, match="bad state node"):
            unpack_tree(bad, {"a0": np.zeros(1)}, TYPES)


def _header(body: bytes) -> dict:
    (hlen,) = struct.unpack_from("<I", body, 4)
    return json.loads(body[8 : 8 + hlen])


def test_the_checkpoint_file_compresses_integer_arrays_only() -> None:
    from vizloc.run.checkpoint import MAGIC

    state = Part(np.arange(50, dtype=np.int32), 1), np.ones(3, dtype=bool), np.ones(3)
    ckpt = Checkpoint(7, 9, state, np.random.default_rng(1).bit_generator.state)
    data = encode_checkpoint(ckpt, TYPES, "key")
    assert data[:4] == MAGIC and struct.unpack_from("<I", data, 4)[0] == zlib.crc32(data[8:])
    packed = {name: flag for name, _, _, _, flag in _header(data[8:])["a"]}
    assert packed == {"a0": True, "a1": True, "a2": False}
    back, key = decode_checkpoint(data, TYPES)
    assert key == "key" and (back.steps, back.next_frame) == (7, 9)
    assert decode_checkpoint(encode_checkpoint(ckpt, TYPES), TYPES)[1] == ""  # no key given
    assert back.rng_state == ckpt.rng_state
    np.testing.assert_array_equal(back.state[0].values, np.arange(50))


@pytest.mark.parametrize("name", ["PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937"])
def test_every_numpy_bit_generator_is_restored_where_it_was(name: str) -> None:
    rng = np.random.Generator(getattr(np.random, name)(3))
    rng.random(10)
    ckpt = Checkpoint(0, 0, None, rng.bit_generator.state)
    again = ckpt.make_rng()
    assert type(again.bit_generator).__name__ == name
    np.testing.assert_array_equal(again.random(5), rng.random(5))


def test_an_unknown_bit_generator_or_a_body_without_a_field_is_refused() -> None:
    from vizloc.run.checkpoint import restore_rng
    from vizloc.run.store import encode_record

    with pytest.raises(ValueError, match="unknown bit generator 'Nope'"):
        restore_rng({"bit_generator": "Nope"})
    with pytest.raises(ValueError, match="unknown bit generator None"):
        restore_rng([])  # type: ignore[arg-type]
    body = encode_record({"steps": 1, "next_frame": 1, "key": "k", "tree": {"v": None}})
    data = b"VZC2" + struct.pack("<I", zlib.crc32(body)) + body
    with pytest.raises(InputError, match=r"here: checkpoint is corrupt \(KeyError: 'rng'\)"):
        decode_checkpoint(data, TYPES, "here")
    bad_rng = encode_record(
        {"steps": 1, "next_frame": 1, "key": "k", "tree": {"v": None}, "rng": {"x": 1}}
    )
    data = b"VZC2" + struct.pack("<I", zlib.crc32(bad_rng)) + bad_rng
    with pytest.raises(InputError, match=r"corrupt \(ValueError: unknown bit generator"):
        decode_checkpoint(data, TYPES)


def _ckpt(steps: int, seed: int = 0) -> Checkpoint:
    return Checkpoint(
        steps, steps + 1, _whole(seed), np.random.default_rng(seed).bit_generator.state
    )


def test_a_checkpoint_is_flushed_by_default_and_is_a_plain_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import stat

    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    old_umask = os.umask(0o022)
    try:
        save_checkpoint(tmp_path, _ckpt(1), TYPES)
    finally:
        os.umask(old_umask)
    # the file's bytes, then the folder's entry for it
    assert synced == [f".{CHECKPOINT_NAME}.tmp{os.getpid()}", tmp_path.name]
    assert stat.S_IMODE((tmp_path / CHECKPOINT_NAME).stat().st_mode) == 0o644


@pytest.mark.parametrize("fsync", [True, False])
def test_a_checkpoint_is_written_whole_under_its_name(tmp_path: Path, fsync: bool) -> None:
    from vizloc.run.checkpoint import checkpoint_steps

    size = save_checkpoint(tmp_path, _ckpt(4), TYPES, "k", fsync=fsync)
    assert size == (tmp_path / CHECKPOINT_NAME).stat().st_size
    assert [p.name for p in tmp_path.iterdir()] == [CHECKPOINT_NAME]  # no temp file left
    save_checkpoint(tmp_path, _ckpt(9), TYPES, "k", fsync=fsync)
    assert checkpoint_steps(tmp_path) == 9
    got = load_checkpoint(tmp_path, TYPES, "k")
    assert got is not None and got.steps == 9 and got.next_frame == 10


def test_checkpoint_steps_reads_the_count_or_none(tmp_path: Path) -> None:
    from vizloc.run.checkpoint import checkpoint_steps

    assert checkpoint_steps(tmp_path) is None
    save_checkpoint(tmp_path, _ckpt(12), TYPES, fsync=False)
    assert checkpoint_steps(tmp_path) == 12
    data = (tmp_path / CHECKPOINT_NAME).read_bytes()
    assert decode_checkpoint(data, TYPES)[1] == ""  # saved without a key
    from vizloc.run.store import encode_record

    def sealed(body: bytes) -> bytes:  # a checksum that matches whatever follows
        return b"VZC2" + struct.pack("<I", zlib.crc32(body)) + body

    for bad in (
        data[:7],
        b"VZC1" + data[4:],
        data[:-1] + bytes([data[-1] ^ 1]),
        sealed(b""),
        sealed(b"VZR1\x05"),
        sealed(b"VZR1\x05\x00\x00\x00[1, 2"),
        sealed(encode_record({"next_frame": 3})),
        sealed(encode_record({"steps": "many"})),
    ):
        (tmp_path / CHECKPOINT_NAME).write_bytes(bad)
        assert checkpoint_steps(tmp_path) is None, bad


def test_an_unreadable_checkpoint_is_refused_naming_it(tmp_path: Path) -> None:
    (tmp_path / CHECKPOINT_NAME).mkdir()
    with pytest.raises(InputError, match="cannot read checkpoint: Is a directory") as exc:
        load_checkpoint(tmp_path, TYPES)
    assert str(tmp_path / CHECKPOINT_NAME) in str(exc.value)


def _keep(folder: Path, steps: int, budget: int | None = None, seed: int = 0) -> None:
    from vizloc.run.checkpoint import keep_in_history

    save_checkpoint(folder, _ckpt(steps, seed), TYPES, "k", fsync=False)
    keep_in_history(folder, steps, budget_bytes=budget)


def _kept(folder: Path) -> list[int]:
    from vizloc.run.checkpoint import HISTORY_DIR

    return sorted(int(p.stem) for p in (folder / HISTORY_DIR).glob("*.bin"))


def test_the_history_keeps_each_checkpoint_as_a_link_and_thins_by_halves(tmp_path: Path) -> None:
    from vizloc.run.checkpoint import HISTORY_DIR, HISTORY_MAX

    _keep(tmp_path, 5)
    kept = tmp_path / HISTORY_DIR / "000000005.bin"
    assert kept.is_file() and kept.stat().st_ino == (tmp_path / CHECKPOINT_NAME).stat().st_ino
    _keep(tmp_path, 5, seed=1)  # the same step again replaces it
    assert _kept(tmp_path) == [5] and kept.read_bytes() == (tmp_path / CHECKPOINT_NAME).read_bytes()
    for k in range(1, HISTORY_MAX + 1):
        _keep(tmp_path, 5 + k)
    # 33 kept: every other one between the first and the newest goes
    assert _kept(tmp_path) == [5, *range(7, 5 + HISTORY_MAX, 2), 5 + HISTORY_MAX]
    assert len(_kept(tmp_path)) == 17


def test_the_history_is_thinned_to_its_budget_keeping_the_first_and_the_newest(
    tmp_path: Path,
) -> None:
    _keep(tmp_path, 0)
    size = (tmp_path / CHECKPOINT_NAME).stat().st_size
    for k in range(1, 6):
        _keep(tmp_path, k, budget=4 * size)
    # four files fit exactly; the fifth went over: 1 and 3 (every other one inside) dropped
    assert _kept(tmp_path) == [0, 2, 4, 5]
    _keep(tmp_path, 6, budget=1)  # nothing fits: the first and the newest stay
    assert _kept(tmp_path) == [0, 6]
    _keep(tmp_path, 7, budget=1)
    assert _kept(tmp_path) == [0, 7]
    _keep(tmp_path, 8, budget=3 * size)
    assert _kept(tmp_path) == [0, 7, 8]


def test_the_nearest_kept_checkpoint_at_or_before_a_step_of_the_same_run(tmp_path: Path) -> None:
    from vizloc.run.checkpoint import HISTORY_DIR, nearest_in_history

    assert nearest_in_history(tmp_path, TYPES, "k", 100) is None
    for k in (0, 10, 20, 30):
        _keep(tmp_path, k)
    hist = tmp_path / HISTORY_DIR
    assert nearest_in_history(tmp_path, TYPES, "k", 25).steps == 20  # type: ignore[union-attr]
    assert nearest_in_history(tmp_path, TYPES, "k", 20).steps == 20  # type: ignore[union-attr]
    assert nearest_in_history(tmp_path, TYPES, "k", 9).steps == 0  # type: ignore[union-attr]
    assert nearest_in_history(tmp_path, TYPES, "other", 30) is None
    (hist / "000000020.bin").unlink()
    (hist / "000000020.bin").write_bytes(b"garbage")  # a damaged one is passed over
    for k in range(30):  # names that are no step count are passed over, wherever listed
        (hist / f"notes-{k}.bin").write_bytes(b"")
    got = nearest_in_history(tmp_path, TYPES, "k", 29)
    assert got is not None and got.steps == 10 and got.next_frame == 11
    np.testing.assert_array_equal(got.state.grid, _whole().grid)


def test_a_damaged_or_foreign_checkpoint_is_refused_naming_its_file(tmp_path: Path) -> None:
    from vizloc.run.checkpoint import CheckpointMismatch

    save_checkpoint(tmp_path, _ckpt(3), TYPES, "mine", fsync=False)
    with pytest.raises(CheckpointMismatch) as exc:
        load_checkpoint(tmp_path, TYPES, "theirs")
    assert exc.value.path == str(tmp_path / CHECKPOINT_NAME)
    assert exc.value.reason == "checkpoint belongs to another run configuration"
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"VZC2" + bytes(20))
    with pytest.raises(InputError) as exc:
        load_checkpoint(tmp_path, TYPES)
    assert exc.value.path == str(tmp_path / CHECKPOINT_NAME)
    assert exc.value.reason == "checkpoint is corrupt (checksum mismatch)"


def test_a_checkpoint_without_a_record_is_corrupt_and_bad_magic_is_named() -> None:
    with pytest.raises(InputError) as exc:
        decode_checkpoint(b"NOPE" + bytes(20), TYPES)
    assert (exc.value.path, exc.value.reason) == (
        "checkpoint",
        "not a vizloc checkpoint (bad magic)",
    )
    for body in (b"", b"VZR1\x05"):  # checksummed, but no record
        data = b"VZC2" + struct.pack("<I", zlib.crc32(body)) + body
        with pytest.raises(InputError) as exc:
            decode_checkpoint(data, TYPES, "here")
        assert exc.value.path == "here" and exc.value.reason.startswith("checkpoint is corrupt (")
