"""Checkpoints: a run's filter state and RNG state after a step, stored durably, for any kind.

A resumed run must produce the same steps as an uninterrupted one, bit for bit. Everything a
step depends on that changes during a run is the kind's filter state (a tree of frozen
dataclasses, tuples and numpy arrays: the route filter's :class:`~vizloc.route.filter.FilterState`,
PF-SLAM's state with its map and loop history) and the state of the run's
``numpy.random.Generator`` (``bit_generator.state``). A :class:`Checkpoint` holds both, with
the number of steps done and the index of the next input (query frame, log scan).

File format (``checkpoint.bin`` in the run store's folder)::

    b"VZC2"   magic
    u32       CRC-32 of the rest (little endian)
    record    a vizloc.run.store record: scalars ``steps``, ``next_frame``, ``rng`` (the bit
              generator's state dict), ``key`` (the run's fingerprint), ``tree`` (the state's
              skeleton, below); arrays ``a0, a1, …`` (the state's arrays, zlib-compressed)

The skeleton is JSON: ``{"d": type name, "f": {field: node}}`` for a dataclass of one of the
kind's state types (:class:`StateTypes`; nothing else is ever constructed), ``{"t": [...]}`` a
tuple, ``{"l": [...]}`` a list, ``{"a": i}`` array ``a{i}``, ``{"z": i, "shape", "dtype"}`` an
integer array that is mostly zeros (a grid: its unknown cells) stored as the flat indices
``a{i}`` and values ``a{i+1}`` of its other cells (an array met twice is stored once and named
twice), ``{"v": value}`` a JSON scalar (floats
round-trip exactly, NaN and infinities included). Integer arrays are zlib-compressed.

The file is written to a temporary name and renamed (optionally with fsync of the file and
the folder), so after a crash it is the previous checkpoint or the new one, never half of one.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import InputError, VizlocError
from vizloc.run.store import decode_record, encode_record

MAGIC = b"VZC2"
CHECKPOINT_NAME = "checkpoint.bin"
_CRC = struct.Struct("<I")
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")
SPARSE_MIN = 4096  # integer arrays at least this big are stored sparse when mostly zeros

StateTypes = Mapping[str, type]  # the dataclasses a kind's state is made of, by name


class CheckpointMismatch(InputError):
    """A checkpoint written by a run of another configuration or seed."""


@dataclass(frozen=True)
class Checkpoint:
    """Where a run stands between two steps.

    steps: steps done (the run's store holds steps ``0 … steps - 1``).
    next_frame: index of the input of step ``steps`` (query frame, log scan).
    state: the kind's filter state after step ``steps - 1`` (its initial state at 0).
    rng_state: ``Generator.bit_generator.state`` at that moment (a dict, JSON-compatible).
    """

    steps: int
    next_frame: int
    state: Any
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


# ------------------------------------------------------------------------------ state trees
def pack_tree(obj: Any, types: StateTypes) -> tuple[Any, list[np.ndarray]]:
    """``(skeleton, arrays)`` of a state tree (see the module docstring)."""
    arrays: list[np.ndarray] = []
    names = {cls: name for name, cls in types.items()}
    seen: dict[int, Any] = {}  # id of an array met before → its node (stored once)

    def node(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            if id(x) in seen:
                return seen[id(x)]
            seen[id(x)] = out = array_node(x)
            return out
        return other_node(x)

    def array_node(x: np.ndarray) -> Any:
        if x.dtype.kind in "iu" and x.size >= SPARSE_MIN and x.size < 2**31:
            nz = np.flatnonzero(x)
            if nz.size * 4 < x.size:  # mostly zeros (a grid's unknown cells): indices + values
                arrays.extend([nz.astype(np.int32), x.reshape(-1)[nz]])
                return {"z": len(arrays) - 2, "shape": list(x.shape), "dtype": x.dtype.str}
        arrays.append(x)
        return {"a": len(arrays) - 1}

    def other_node(x: Any) -> Any:
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            name = names.get(type(x))
            if name is None:
                raise TypeError(f"{type(x).__name__} is not one of the state types {sorted(types)}")
            return {
                "d": name,
                "f": {f.name: node(getattr(x, f.name)) for f in dataclasses.fields(x)},
            }
        if isinstance(x, tuple):
            return {"t": [node(v) for v in x]}
        if isinstance(x, list):
            return {"l": [node(v) for v in x]}
        if isinstance(x, np.generic):
            return {"v": x.item()}
        if x is None or isinstance(x, bool | int | float | str):
            return {"v": x}
        raise TypeError(f"a checkpoint cannot hold a {type(x).__name__}")

    return node(obj), arrays


def unpack_tree(skeleton: Any, arrays: Mapping[str, np.ndarray], types: StateTypes) -> Any:
    """Inverse of :func:`pack_tree`; arrays come back as writable copies, like a live state
    (one array for every node that names the same stored one, as the packed state shared it)."""
    made: dict[tuple[str, int], np.ndarray] = {}

    def array(kind: str, i: int, n: dict[str, Any]) -> np.ndarray:
        if (kind, i) not in made:
            if kind == "a":
                made[kind, i] = np.array(arrays[f"a{i}"])
            else:
                out = np.zeros(int(np.prod(n["shape"])), dtype=np.dtype(n["dtype"]))
                out[arrays[f"a{i}"]] = arrays[f"a{i + 1}"]
                made[kind, i] = out.reshape(n["shape"])
        return made[kind, i]

    def value(n: Any) -> Any:
        if not isinstance(n, dict) or len(n) not in (1, 2, 3):
            raise ValueError(f"bad state node {n!r:.80}")
        if "a" in n:
            return array("a", int(n["a"]), n)
        if "z" in n:
            return array("z", int(n["z"]), n)
        if "d" in n:
            cls = types.get(n["d"])
            if cls is None:
                raise ValueError(f"unknown state type {n['d']!r}")
            return cls(**{k: value(v) for k, v in n["f"].items()})
        if "t" in n:
            return tuple(value(v) for v in n["t"])
        if "l" in n:
            return [value(v) for v in n["l"]]
        return n["v"]

    return value(skeleton)


# ------------------------------------------------------------------------------------ files
def encode_checkpoint(ckpt: Checkpoint, types: StateTypes, key: str = "") -> bytes:
    """The checkpoint file's bytes (see the module docstring)."""
    skeleton, arrays = pack_tree(ckpt.state, types)
    rec: dict[str, Any] = {
        "steps": int(ckpt.steps),
        "next_frame": int(ckpt.next_frame),
        "rng": ckpt.rng_state,
        "key": key,
        "tree": skeleton,
    }
    names = [f"a{i}" for i in range(len(arrays))]
    rec.update(zip(names, arrays, strict=True))
    # integers (grid cells, their indices) compress well; the floats of scans and particles
    # hardly at all, for most of the time zlib would take
    packed = [name for name, a in zip(names, arrays, strict=True) if a.dtype.kind in "iub"]
    body = encode_record(rec, compress=packed)
    return MAGIC + _CRC.pack(zlib.crc32(body)) + body


def decode_checkpoint(
    buf: bytes, types: StateTypes, where: str | Path = "checkpoint"
) -> tuple[Checkpoint, str]:
    """Inverse of :func:`encode_checkpoint`: ``(checkpoint, key)``; InputError when damaged."""
    if len(buf) < 8 or buf[:4] != MAGIC:
        raise InputError(where, "not a vizloc checkpoint (bad magic)")
    (crc,) = _CRC.unpack_from(buf, 4)
    body = buf[8:]
    if zlib.crc32(body) != crc:
        raise InputError(where, "checkpoint is corrupt (checksum mismatch)")
    try:
        rec = decode_record(body)
        state = unpack_tree(rec["tree"], rec, types)
        ckpt = Checkpoint(int(rec["steps"]), int(rec["next_frame"]), state, dict(rec["rng"]))
        restore_rng(ckpt.rng_state)  # refuses a state numpy cannot load
        return ckpt, str(rec["key"])
    except (VizlocError, KeyError, IndexError, TypeError, ValueError, struct.error) as exc:
        raise InputError(where, f"checkpoint is corrupt ({type(exc).__name__}: {exc})") from None


def save_checkpoint(
    folder: str | Path, ckpt: Checkpoint, types: StateTypes, key: str = "", fsync: bool = True
) -> int:
    """Write ``folder/checkpoint.bin`` atomically (temp file + rename); returns its size.

    ``fsync`` also flushes the file and the folder to the disk (survives a power cut, not just
    a killed process).
    """
    folder = Path(folder)
    data = encode_checkpoint(ckpt, types, key)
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


HISTORY_DIR = "checkpoints"
HISTORY_MAX = 32  # checkpoints kept besides the last one, thinned by halves beyond it


def keep_in_history(folder: str | Path, steps: int, budget_bytes: int | None = None) -> None:
    """Keep the checkpoint just written in ``folder`` as ``checkpoints/<steps>.bin`` (a hard
    link: the next checkpoint replaces ``checkpoint.bin`` by a rename, so this one stays).

    Forks start from the nearest kept checkpoint (:func:`nearest_in_history`). At most
    :data:`HISTORY_MAX` are kept, and at most ``budget_bytes`` of them: beyond either, every
    other one is dropped (the first and the newest stay), so the history thins evenly.
    """
    folder = Path(folder)
    hist = folder / HISTORY_DIR
    hist.mkdir(exist_ok=True)
    target = hist / f"{steps:09d}.bin"
    target.unlink(missing_ok=True)
    os.link(folder / CHECKPOINT_NAME, target)
    kept = sorted(hist.glob("*.bin"))

    def too_many(files: list[Path]) -> bool:
        if len(files) > HISTORY_MAX:
            return True
        return (
            budget_bytes is not None
            and len(files) > 2
            and sum(f.stat().st_size for f in files) > budget_bytes
        )

    while too_many(kept):
        drop = kept[1:-1:2]
        for f in drop:
            f.unlink(missing_ok=True)
        kept = [f for f in kept if f not in drop]


def nearest_in_history(
    folder: str | Path, types: StateTypes, key: str, at_most: int
) -> Checkpoint | None:
    """The kept checkpoint with the most steps, but at most ``at_most``, of the run with
    fingerprint ``key`` (None when there is none; a damaged one is passed over)."""
    hist = Path(folder) / HISTORY_DIR
    if not hist.is_dir():
        return None
    candidates = []
    for f in hist.glob("*.bin"):
        try:
            steps = int(f.stem)
        except ValueError:
            continue
        if steps <= at_most:
            candidates.append((steps, f))
    for _, f in sorted(candidates, reverse=True):
        try:
            ckpt, stored_key = decode_checkpoint(f.read_bytes(), types, f)
        except (OSError, InputError):
            continue
        if stored_key == key:
            return ckpt
    return None


def checkpoint_steps(folder: str | Path) -> int | None:
    """The step count of the checkpoint in ``folder`` (None when there is none or it is
    damaged), read without building its state."""
    try:
        buf = (Path(folder) / CHECKPOINT_NAME).read_bytes()
    except OSError:
        return None
    if len(buf) < 8 or buf[:4] != MAGIC or zlib.crc32(buf[8:]) != _CRC.unpack_from(buf, 4)[0]:
        return None
    try:
        return int(decode_record(buf[8:], fields=())["steps"])
    except (VizlocError, KeyError, TypeError, ValueError, struct.error):  # checksummed garbage
        return None


def load_checkpoint(
    folder: str | Path, types: StateTypes, key: str | None = None
) -> Checkpoint | None:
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
    ckpt, stored_key = decode_checkpoint(buf, types, path)
    if key is not None and stored_key != key:
        raise CheckpointMismatch(path, "checkpoint belongs to another run configuration")
    return ckpt
