"""Checkpoints and resume: a run cut at step k and resumed equals the uninterrupted run exactly."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import InputError
from vizloc.io.sources import open_source
from vizloc.route.engine import (
    IndexTruth,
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
        from vizloc.route.engine import IndexTruth, LocalizeConfig, initial_checkpoint, localize_steps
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
