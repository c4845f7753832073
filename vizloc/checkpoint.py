"""Checkpoints of a visual run: the filter state and the RNG state after a step, stored durably.

A resumed run must produce the same steps as an uninterrupted one, bit for bit. Everything a
step depends on that changes during a run is the :class:`~vizloc.route_filter.FilterState`
(particles, log weights, AMCL averages, convergence flag, time of the last frame, the running
per-key-frame means) and the state of the run's ``numpy.random.Generator``
(``bit_generator.state``). A :class:`Checkpoint` holds both, with the number of steps done and
the index of the next query frame; :func:`vizloc.engine.localize_steps` starts from one and
yields one after every step.

File format (``checkpoint.bin`` in the run store's folder)::

    b"VZC1"   magic
    u32       CRC-32 of the rest (little endian)
    record    a vizloc.store record: scalars ``steps``, ``next_frame``, ``converged``,
              ``has_t``, ``rng`` (the bit generator's state dict), ``key`` (the run's
              fingerprint); arrays ``particles`` (N, 2) f8, ``log_w`` (N,) f8,
              ``floats`` (3,) f8 = w_slow, w_fast, t_s, and ``kf_mean`` (M,) f8,
              ``kf_count`` (M,) i8 when the filter keeps them; scalar ``localization`` and
              arrays ``recent`` / ``recent_top`` f8 (the localization state and its memory)

The file is written to a temporary name and renamed (optionally with fsync of the file and
the folder), so after a crash it is the previous checkpoint or the new one, never half of one.
Every array is stored at full precision: a checkpoint restores the exact floats.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import InputError
from vizloc.route_filter import FilterState
from vizloc.store import decode_record, encode_record

MAGIC = b"VZC1"
CHECKPOINT_NAME = "checkpoint.bin"
_CRC = struct.Struct("<I")
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")


class CheckpointMismatch(InputError):
    """A checkpoint written by a run of another configuration or seed."""


@dataclass(frozen=True)
class Checkpoint:
    """Where a run stands between two steps.

    steps: steps done (the run's store holds steps ``0 … steps - 1``).
    next_frame: index of the query frame of step ``steps``.
    state: the filter state after step ``steps - 1`` (the initial state when ``steps == 0``).
    rng_state: ``Generator.bit_generator.state`` at that moment (a dict, JSON-compatible).
    """

    steps: int
    next_frame: int
    state: FilterState
    rng_state: dict[str, Any]

    def make_rng(self) -> np.random.Generator:
        """A new Generator positioned exactly where the run's generator was."""
        return restore_rng(self.rng_state)


def restore_rng(rng_state: dict[str, Any]) -> np.random.Generator:
    """A Generator whose bit generator has ``rng_state`` (from ``bit_generator.state``)."""
    name = rng_state.get("bit_generator") if isinstance(rng_state, dict) else None
    if name not in _BIT_GENERATORS:
        raise ValueError(f"unknown bit generator {name!r}; known: {_BIT_GENERATORS}")
    bit_gen = getattr(np.random, name)()
    bit_gen.state = rng_state
    return np.random.Generator(bit_gen)


def encode_checkpoint(ckpt: Checkpoint, key: str = "") -> bytes:
    """The checkpoint file's bytes (see the module docstring)."""
    st = ckpt.state
    rec: dict[str, Any] = {
        "steps": int(ckpt.steps),
        "next_frame": int(ckpt.next_frame),
        "converged": bool(st.converged),
        "has_t": st.t_s is not None,
        "rng": ckpt.rng_state,
        "key": key,
        "particles": np.asarray(st.particles, dtype=np.float64),
        "log_w": np.asarray(st.log_w, dtype=np.float64),
        "floats": np.array(
            [st.w_slow, st.w_fast, np.nan if st.t_s is None else st.t_s], dtype=np.float64
        ),
    }
    if st.kf_mean is not None and st.kf_count is not None:
        rec["kf_mean"] = np.asarray(st.kf_mean, dtype=np.float64)
        rec["kf_count"] = np.asarray(st.kf_count, dtype=np.int64)
    rec["localization"] = st.localization
    for name in ("recent", "recent_top"):
        value = getattr(st, name)
        if value is not None:
            rec[name] = np.asarray(value, dtype=np.float64)
    body = encode_record(rec)
    return MAGIC + _CRC.pack(zlib.crc32(body)) + body


def decode_checkpoint(buf: bytes, where: str | Path = "checkpoint") -> tuple[Checkpoint, str]:
    """Inverse of :func:`encode_checkpoint`: ``(checkpoint, key)``; InputError when damaged."""
    if len(buf) < 8 or buf[:4] != MAGIC:
        raise InputError(where, "not a vizloc checkpoint (bad magic)")
    (crc,) = _CRC.unpack_from(buf, 4)
    body = buf[8:]
    if zlib.crc32(body) != crc:
        raise InputError(where, "checkpoint is corrupt (checksum mismatch)")
    try:
        rec = decode_record(body)
        floats = rec["floats"]
        kf_mean = rec.get("kf_mean")
        kf_count = rec.get("kf_count")
        state = FilterState(
            particles=np.array(rec["particles"]),  # writable copies, like a live state
            log_w=np.array(rec["log_w"]),
            w_slow=float(floats[0]),
            w_fast=float(floats[1]),
            converged=bool(rec["converged"]),
            t_s=float(floats[2]) if rec["has_t"] else None,
            kf_mean=None if kf_mean is None else np.array(kf_mean),
            kf_count=None if kf_count is None else np.array(kf_count),
            localization=str(rec.get("localization", "searching")),
            recent=None if rec.get("recent") is None else np.array(rec["recent"]),
            recent_top=None if rec.get("recent_top") is None else np.array(rec["recent_top"]),
        )
        ckpt = Checkpoint(int(rec["steps"]), int(rec["next_frame"]), state, dict(rec["rng"]))
        restore_rng(ckpt.rng_state)  # refuses a state numpy cannot load
        return ckpt, str(rec["key"])
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise InputError(where, f"checkpoint is corrupt ({type(exc).__name__}: {exc})") from None


def save_checkpoint(folder: str | Path, ckpt: Checkpoint, key: str = "", fsync: bool = True) -> int:
    """Write ``folder/checkpoint.bin`` atomically (temp file + rename); returns its size.

    ``fsync`` also flushes the file and the folder to the disk (survives a power cut, not just
    a killed process).
    """
    folder = Path(folder)
    data = encode_checkpoint(ckpt, key)
    final = folder / CHECKPOINT_NAME
    tmp = folder / f".{CHECKPOINT_NAME}.tmp{os.getpid()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        if fsync:
            os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, final)
    if fsync:
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return len(data)


def load_checkpoint(folder: str | Path, key: str | None = None) -> Checkpoint | None:
    """The checkpoint in ``folder``, or None when there is none.

    Raises InputError when the file is damaged, :class:`CheckpointMismatch` when (with
    ``key``) it belongs to another run configuration.
    """
    path = Path(folder) / CHECKPOINT_NAME
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InputError(path, f"cannot read checkpoint: {exc.strerror}") from None
    ckpt, stored_key = decode_checkpoint(buf, path)
    if key is not None and stored_key != key:
        raise CheckpointMismatch(path, "checkpoint belongs to another run configuration")
    return ckpt
