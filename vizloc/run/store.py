"""RunStore: the append-only on-disk record of a run, any step read in O(1).

A run folder holds three files::

    meta.json   run metadata (JSON object), rewritten atomically (temp file + rename)
    steps.dat   the step records, one after another
    steps.idx   one 24-byte entry per record: offset u64, length u64, CRC-32 u32, 4 pad bytes
                (little endian)

A record is ``b"VZR1"``, a u32 header length, a JSON header, then the array payloads, each
starting on an 8-byte boundary. The header is ``{"s": {scalars}, "a": [[name, dtype, shape,
nbytes, zlib?], ...]}``: scalars are anything JSON can hold; arrays are stored raw (or zlib
compressed for the names the writer asks for) and come back as read-only numpy arrays.

Crash safety: a record is written to ``steps.dat`` before its index entry is appended, and the
entry carries the record's CRC-32. Opening a store checks the last entries against the data and
drops a torn tail (a partial entry, an entry pointing past the data, a CRC mismatch), so after a
``kill -9`` the store reads as the steps that were completely written. Readers use ``pread`` on
the open files, so a dashboard may read a store while another thread or process appends to it.

Damage that a crash cannot explain (garbage in the data, an index cut short, fewer steps than
the metadata's ``steps`` of a finished run) is :class:`StoreCorrupt`: :meth:`RunStore.check`
looks for it when a store is opened, :meth:`RunStore.read` when a record's checksum is wrong.
:meth:`RunStore.truncate` cuts a store back to its first ``n`` steps (to resume a run from a
checkpoint).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Collection, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from vizloc.errors import InputError, VizlocError

MAGIC = b"VZR1"
_INDEX = struct.Struct("<QQI4x")
_HEADER_LEN = struct.Struct("<I")
META_NAME = "meta.json"
DATA_NAME = "steps.dat"
INDEX_NAME = "steps.idx"

Record = dict[str, Any]


class StoreCorrupt(InputError):
    """A run store whose files do not hold what its index or metadata say."""


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` through a temp file and a rename (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True, default=_json_default)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def encode_record(record: Mapping[str, Any], compress: Collection[str] = ()) -> bytes:
    """Serialise one record (see the module docstring for the layout)."""
    scalars: dict[str, Any] = {}
    arrays: list[list[Any]] = []
    payloads: list[bytes] = []
    for name, value in record.items():
        if isinstance(value, np.ndarray):
            arr = np.ascontiguousarray(value)
            if arr.dtype.hasobject:
                raise VizlocError(f"record field {name!r}: object arrays cannot be stored")
            raw = arr.tobytes()
            packed = name in compress
            if packed:
                raw = zlib.compress(raw, 1)
            arrays.append([name, arr.dtype.str, list(arr.shape), len(raw), packed])
            payloads.append(raw)
        elif isinstance(value, np.generic):
            scalars[name] = value.item()
        else:
            scalars[name] = value
    header = json.dumps({"s": scalars, "a": arrays}, default=_json_default).encode()
    head = MAGIC + _HEADER_LEN.pack(len(header)) + header
    parts = [head]
    pos = len(head)
    for raw in payloads:
        pad = (-pos) % 8
        parts.append(b"\0" * pad)
        parts.append(raw)
        pos += pad + len(raw)
    return b"".join(parts)


def decode_record(buf: bytes, fields: Collection[str] | None = None) -> Record:
    """Inverse of :func:`encode_record`; arrays are read-only views of ``buf`` (or copies).

    With ``fields``, only those arrays are decoded (scalars always are: they are cheap).
    """
    if buf[:4] != MAGIC:
        raise VizlocError("not a vizloc step record (bad magic)")
    (hlen,) = _HEADER_LEN.unpack_from(buf, 4)
    header = json.loads(buf[8 : 8 + hlen])
    out: Record = dict(header["s"])
    pos = 8 + hlen
    for name, dtype, shape, nbytes, packed in header["a"]:
        pos += (-pos) % 8
        raw = buf[pos : pos + nbytes]
        pos += nbytes
        if fields is not None and name not in fields:
            continue
        if packed:
            raw = zlib.decompress(raw)
        arr = np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape)
        arr.flags.writeable = False
        out[name] = arr
    return out


class RunStore:
    """Append-only record of a run's steps with O(1) random access.

    Use :meth:`create` for a new run, :meth:`open` to read (or, with ``writable=True``, to go
    on appending after an interruption). A store is also a context manager.
    """

    def __init__(self, path: Path, meta: dict[str, Any], writable: bool) -> None:
        self.path = Path(path)
        self._meta = meta
        self.writable = writable
        flags = os.O_RDWR if writable else os.O_RDONLY
        self._data_fd = os.open(self.path / DATA_NAME, flags)
        self._index_fd = os.open(self.path / INDEX_NAME, flags)
        self._data_end = os.fstat(self._data_fd).st_size
        self._valid = 0
        self._index_seen = 0
        self.torn = 0  # index entries dropped at open (a torn tail)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, meta: Mapping[str, Any]) -> RunStore:
        """Create a new store in ``path`` (which must not exist, or be an empty folder)."""
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise VizlocError(f"{path}: run folder exists and is not empty")
        path.mkdir(parents=True, exist_ok=True)
        (path / DATA_NAME).touch()
        (path / INDEX_NAME).touch()
        write_json_atomic(path / META_NAME, dict(meta))
        return cls(path, dict(meta), writable=True)

    @classmethod
    def open(cls, path: str | Path, writable: bool = False) -> RunStore:
        """Open a store; a torn tail left by a crash is ignored (truncated if writable)."""
        path = Path(path)
        for name in (META_NAME, DATA_NAME, INDEX_NAME):
            if not (path / name).is_file():
                raise InputError(path, f"not a run store: {name} is missing")
        try:
            meta = json.loads((path / META_NAME).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(path / META_NAME, f"corrupt run metadata: {exc}") from exc
        if not isinstance(meta, dict):
            raise InputError(path / META_NAME, "corrupt run metadata: not a JSON object")
        store = cls(path, meta, writable)
        store._recover()
        return store

    def _recover(self) -> None:
        """Find the last complete record; drop any torn tail."""
        data_size = os.fstat(self._data_fd).st_size
        n = os.fstat(self._index_fd).st_size // _INDEX.size
        while n > 0:
            offset, length, crc = self._entry(n - 1)
            if offset + length <= data_size:
                buf = os.pread(self._data_fd, length, offset)
                if len(buf) == length and zlib.crc32(buf) == crc:
                    break
            n -= 1
        if n == 0:
            data_end = 0
        else:
            offset, length, _ = self._entry(n - 1)
            data_end = offset + length
        self._valid = n
        index_bytes = os.fstat(self._index_fd).st_size
        self._index_seen = index_bytes // _INDEX.size
        self.torn = self._index_seen - n + (1 if index_bytes % _INDEX.size else 0)
        self._data_end = data_end
        if self.writable:
            os.ftruncate(self._index_fd, n * _INDEX.size)
            os.ftruncate(self._data_fd, data_end)

    # -- reading --------------------------------------------------------------------------
    @property
    def meta(self) -> dict[str, Any]:
        """The run metadata (a copy; change it with :meth:`update_meta`)."""
        return dict(self._meta)

    def reload_meta(self) -> dict[str, Any]:
        """Re-read ``meta.json`` (another process may have updated it)."""
        self._meta = json.loads((self.path / META_NAME).read_text(encoding="utf-8"))
        return self.meta

    def __len__(self) -> int:
        if self.writable:
            return self._valid
        # A reader sees steps appended since it opened (a live writer elsewhere); the writer
        # appends data before the index entry, so every new entry is complete.
        # A writer that resumed from a checkpoint may have cut the store back: follow it down.
        n = os.fstat(self._index_fd).st_size // _INDEX.size
        if n != self._index_seen:
            self._index_seen = n
            self._valid = n
        return self._valid

    def _entry(self, k: int) -> tuple[int, int, int]:
        raw = os.pread(self._index_fd, _INDEX.size, k * _INDEX.size)
        if len(raw) != _INDEX.size:
            raise IndexError(k)
        offset, length, crc = _INDEX.unpack(raw)
        return int(offset), int(length), int(crc)

    def read(self, k: int, fields: Collection[str] | None = None) -> Record:
        """Step ``k`` (negative counts from the end) as a dict; arrays are read-only.

        ``fields`` limits the arrays decoded (e.g. skip particles when only scalars are needed).
        """
        return decode_record(self.read_raw(k), fields)

    def read_raw(self, k: int) -> bytes:
        """The stored bytes of step ``k`` (its checksum checked), as :func:`encode_record`
        wrote them."""
        n = len(self)
        if k < 0:
            k += n
        if not 0 <= k < n:
            raise IndexError(f"step {k} out of range (run has {n} steps)")
        offset, length, crc = self._entry(k)
        buf = os.pread(self._data_fd, length, offset)
        if len(buf) != length or zlib.crc32(buf) != crc:
            raise StoreCorrupt(self.path / DATA_NAME, f"step {k} is corrupt (checksum mismatch)")
        return buf

    def read_field(self, name: str, steps: range | None = None) -> list[Any]:
        """One field of every step (or of ``steps``), e.g. for time series."""
        rng = steps if steps is not None else range(len(self))
        return [self.read(k).get(name) for k in rng]

    # -- writing --------------------------------------------------------------------------
    def append(self, record: Mapping[str, Any], compress: Collection[str] = ()) -> int:
        """Append one record; returns its step number. Data first, then the index entry."""
        return self.append_raw(encode_record(record, compress))

    def append_raw(self, buf: bytes) -> int:
        """Append a record already encoded (:meth:`read_raw` of another store); its number."""
        if not self.writable:
            raise VizlocError(f"{self.path}: run store is open read-only")
        offset = self._data_end
        written = os.pwrite(self._data_fd, buf, offset)
        if written != len(buf):
            raise OSError(f"{self.path / DATA_NAME}: short write ({written} of {len(buf)})")
        entry = _INDEX.pack(offset, len(buf), zlib.crc32(buf))
        os.pwrite(self._index_fd, entry, self._valid * _INDEX.size)
        self._data_end = offset + len(buf)
        self._valid += 1
        return self._valid - 1

    def truncate(self, n: int) -> None:
        """Keep only steps ``0 … n - 1`` (index first, so a crash in between stays readable)."""
        if not self.writable:
            raise VizlocError(f"{self.path}: run store is open read-only")
        if not 0 <= n <= self._valid:
            raise IndexError(f"cannot truncate {self._valid} steps to {n}")
        data_end = 0
        if n:
            offset, length, _ = self._entry(n - 1)
            data_end = offset + length
        os.ftruncate(self._index_fd, n * _INDEX.size)
        os.ftruncate(self._data_fd, data_end)
        self._valid = n
        self._data_end = data_end

    def check(self, expected_steps: int | None = None, finished: bool = False) -> None:
        """Raise :class:`StoreCorrupt` with the reason when the store is damaged.

        Checks every index entry (in order, inside the data file), the checksum of the first
        and the last record, and the count: at least ``expected_steps`` (what the catalogue
        last saw), exactly the metadata's ``steps`` once finished. A torn tail is a crash's
        mark and fine while a run is interrupted; in a ``finished`` run it is damage.
        """
        n = len(self)
        where = self.path
        if finished and self.torn:
            raise StoreCorrupt(where, f"the finished run has {self.torn} torn index entries")
        meta_steps = self._meta.get("steps")
        if finished and isinstance(meta_steps, int) and n != meta_steps:
            raise StoreCorrupt(where, f"{n} readable steps, the run finished with {meta_steps}")
        if expected_steps is not None and n < expected_steps:
            raise StoreCorrupt(where, f"{n} readable steps, {expected_steps} were stored")
        if n == 0:
            return
        raw = os.pread(self._index_fd, n * _INDEX.size, 0)
        table = np.frombuffer(
            raw, dtype=np.dtype([("o", "<u8"), ("n", "<u8"), ("c", "<u4"), ("p", "V4")])
        )
        ends = table["o"] + table["n"]
        if table["o"][0] != 0 or np.any(table["o"][1:] != ends[:-1]):
            bad = (
                0 if table["o"][0] != 0 else int(np.flatnonzero(table["o"][1:] != ends[:-1])[0]) + 1
            )
            raise StoreCorrupt(
                where / INDEX_NAME, f"index entry {bad} does not follow the one before"
            )
        if int(ends[-1]) > os.fstat(self._data_fd).st_size:
            raise StoreCorrupt(where / DATA_NAME, "the data file is shorter than its index")
        for k in {0, n - 1}:
            self.read(k, fields=())

    def update_meta(self, **fields: Any) -> None:
        """Merge ``fields`` into the metadata and rewrite ``meta.json`` atomically."""
        self._meta.update(fields)
        write_json_atomic(self.path / META_NAME, self._meta)

    def sync(self) -> None:
        """Flush the data and index files to the disk (fsync)."""
        os.fsync(self._data_fd)
        os.fsync(self._index_fd)

    def disk_bytes(self) -> int:
        """Bytes on disk of the store's files."""
        return sum((self.path / n).stat().st_size for n in (META_NAME, DATA_NAME, INDEX_NAME))

    def close(self) -> None:
        for fd in (self._data_fd, self._index_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self._data_fd = self._index_fd = -1

    def __enter__(self) -> RunStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
