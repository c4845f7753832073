"""Ground truth of a query as a frame correspondence: a CSV table or VPR-Bench's ``.npy``.

Correspondence CSV (``--truth FILE.csv --tolerance FRAMES``)::

    frame,ref_frame
    0,199
    1,198
    ...

``frame`` is the query's frame index as vizloc numbers it (the position in the sorted image
folder, or the video frame number); ``ref_frame`` the index of the frame of the *reference*
drive (the one the map was built from) that shows the same place. Extra columns are ignored;
query frames that are not listed have no truth (they are left out of every statistic). The
error of a step is ``|estimate_frame - ref_frame|`` in frames.

VPR-Bench ground truth (``ground_truth_new.npy``, Zaffar et al., IJCV 2021): an object array
of shape ``(Q, 2)``, row ``[query_idx, [correct ref idx, ...]]``. The error of a step is the
distance in frames to the nearest correct reference frame, so the default tolerance of 0.5
means "the estimate rounds to one of the listed frames". Listed reference frames the map does
not have (Gardens Point's file lists 200 and 201 for its last rows) are dropped; a row left
with none is an error.

The ``.npy`` of object rows is a pickle; it is read with an unpickler that builds numpy arrays,
dtypes and lists and nothing else (a pickle can name any callable; an uploaded file must not
run code), so the file of an upload and the file of the command line are read the same way.

Both readers refuse a missing column, a non-integer, a duplicate query frame, a query frame
outside the query and a reference frame outside the map with an
:class:`~vizloc.errors.InputError` naming the file and the line (the row, for ``.npy``).
"""

from __future__ import annotations

import csv
import importlib
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import InputError
from vizloc.io.sources import open_source

CSV_COLUMNS = ("frame", "ref_frame")


def is_correspondence_csv(path: str | Path) -> bool:
    """True when ``path`` is a CSV whose header holds ``frame`` and ``ref_frame``."""
    p = Path(path)
    if p.suffix.lower() != ".csv" or not p.is_file():
        return False
    with p.open(encoding="utf-8", newline="") as fh:
        header = fh.readline()
    names = [h.strip().lower() for h in header.split(",")]
    return "ref_frame" in names


def _int(text: str, what: str, path: Path, line: int) -> int:
    t = text.strip()
    try:
        return int(t)
    except ValueError:
        raise InputError(path, f"{what} {t!r} is not an integer", line) from None


def _check_frames(
    path: Path,
    line: int,
    frame: int,
    refs: list[int],
    query_frames: int | None,
    map_frames: np.ndarray | None,
) -> None:
    if frame < 0 or (query_frames is not None and frame >= query_frames):
        size = "" if query_frames is None else f" [0, {query_frames})"
        raise InputError(path, f"frame {frame} is outside the query{size}", line)
    if map_frames is not None:
        lo, hi = int(map_frames.min()), int(map_frames.max())
        for r in refs:
            if r < lo or r > hi:
                raise InputError(
                    path, f"ref_frame {r} is outside the map (frames {lo} … {hi})", line
                )


def read_correspondence_csv(
    path: str | Path, query_frames: int | None = None, map_frames: np.ndarray | None = None
) -> dict[int, np.ndarray]:
    """``{query frame: (1,) reference frame}`` from a ``frame,ref_frame`` CSV (see above).

    ``query_frames``: the query's frame count; ``map_frames``: the reference frame indices the
    map covers (its ``frames_index``); either is checked when given.
    """
    p = Path(path)
    out: dict[int, np.ndarray] = {}
    try:
        fh = p.open(encoding="utf-8", newline="")
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(p, "empty file; expected a header frame,ref_frame", 1)
        names = [h.strip().lower() for h in header]
        missing = [c for c in CSV_COLUMNS if c not in names]
        if missing:
            raise InputError(p, f"missing column(s) {', '.join(missing)} in the header", 1)
        i_frame, i_ref = names.index("frame"), names.index("ref_frame")
        for line, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) <= max(i_frame, i_ref):
                raise InputError(p, f"expected {len(names)} columns, got {len(row)}", line)
            frame = _int(row[i_frame], "frame", p, line)
            ref = _int(row[i_ref], "ref_frame", p, line)
            _check_frames(p, line, frame, [ref], query_frames, map_frames)
            if frame in out:
                raise InputError(p, f"frame {frame} is listed twice", line)
            out[frame] = np.array([ref], dtype=np.int64)
    if not out:
        raise InputError(p, "no rows")
    return out


# What an object array's pickle may name: numpy's array and dtype reconstruction (module
# ``numpy.core`` in files written by numpy < 2, ``numpy._core`` since).
_NUMPY_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
}


class _NumpyUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`_NUMPY_GLOBALS`."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _NUMPY_GLOBALS:
            raise pickle.UnpicklingError(f"it names {module}.{name}; only numpy arrays are read")
        if module == "numpy.core.multiarray":  # numpy 2's name, without its deprecation warning
            module = "numpy._core.multiarray"
        return getattr(importlib.import_module(module), name)


def load_npy(path: Path) -> np.ndarray:
    """The array of a ``.npy`` file; an object array's pickle through :class:`_NumpyUnpickler`."""
    with path.open("rb") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            _shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            _shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        if not dtype.hasobject:
            fh.seek(0)
            return np.asarray(np.load(fh, allow_pickle=False))
        arr = _NumpyUnpickler(fh).load()
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"it holds a {type(arr).__name__}, not an array")
    return arr


def read_vprbench_npy(
    path: str | Path, query_frames: int | None = None, map_frames: np.ndarray | None = None
) -> dict[int, np.ndarray]:
    """``{query frame: (k,) correct reference frames}`` from VPR-Bench's ``ground_truth_new.npy``."""
    p = Path(path)
    try:
        arr = load_npy(p)
    except (OSError, ValueError, EOFError, pickle.UnpicklingError) as exc:
        raise InputError(p, f"not a readable .npy file ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise InputError(p, f"expected rows [query_idx, [ref idx, ...]], got shape {arr.shape}")
    out: dict[int, np.ndarray] = {}
    for row_no, (q, refs) in enumerate(arr.tolist()):
        line = row_no + 1
        if isinstance(q, bool) or not isinstance(q, (int, np.integer)):
            raise InputError(p, f"query index {q!r} is not an integer", line)
        ref_list = list(np.atleast_1d(np.asarray(refs, dtype=object)).tolist())
        bad = [r for r in ref_list if isinstance(r, bool) or not isinstance(r, (int, np.integer))]
        if bad or not ref_list:
            raise InputError(p, f"reference indices {refs!r} are not a list of integers", line)
        kept = [int(r) for r in ref_list]
        if map_frames is not None:
            lo, hi = int(map_frames.min()), int(map_frames.max())
            kept = [r for r in kept if lo <= r <= hi]
            if not kept:
                raise InputError(
                    p, f"none of the reference frames {ref_list} is in the map ({lo} … {hi})", line
                )
        _check_frames(p, line, int(q), kept, query_frames, None)
        if int(q) in out:
            raise InputError(p, f"query frame {q} is listed twice", line)
        out[int(q)] = np.array(kept, dtype=np.int64)
    return out


@dataclass(frozen=True)
class CorrespondenceTruth:
    """Truth from a frame correspondence: query frame → the correct reference frames.

    ``at`` gives the first listed reference frame (and its arc length); the error is the
    distance in frames to the nearest correct one. Unlisted query frames have no truth (NaN).
    """

    kmap: object  # KeyframeMap (typed loosely: this module is imported by vizloc.route.engine)
    table: dict[int, np.ndarray]
    tolerance: float = 2.0
    unit: str = "frames"

    def at(self, frame_index: int, t_s: float) -> tuple[float, float]:
        refs = self.table.get(int(frame_index))
        if refs is None:
            return float("nan"), float("nan")
        s = float(self.kmap.s_of_frame(np.array([refs[0]]))[0])  # type: ignore[attr-defined]
        return s, float(refs[0])

    def error(
        self,
        step_est_s_m: float,
        est_frame: float,
        truth: tuple[float, float],
        frame_index: int | None = None,
    ) -> float:
        refs = None if frame_index is None else self.table.get(int(frame_index))
        if refs is None:
            if not np.isfinite(truth[1]):
                return float("nan")
            refs = np.array([truth[1]])
        return float(np.min(np.abs(refs - est_frame)))


def query_frame_count(query: str | Path, fps: float | None = None) -> int:
    """How many frames the query video or image folder has (for checking a truth table)."""
    with open_source(query, fps=fps) as src:
        return int(src.meta.frames)


def load_correspondence(
    kmap: object,
    path: str | Path,
    tolerance: float | None,
    query_frames: int | None = None,
) -> CorrespondenceTruth:
    """A :class:`CorrespondenceTruth` from a ``frame,ref_frame`` CSV or a VPR-Bench ``.npy``."""
    map_frames = np.asarray(kmap.frames_index)  # type: ignore[attr-defined]
    p = Path(path)
    if p.suffix.lower() == ".npy":
        table = read_vprbench_npy(p, query_frames, map_frames)
        return CorrespondenceTruth(kmap, table, 0.5 if tolerance is None else tolerance)
    table = read_correspondence_csv(p, query_frames, map_frames)
    return CorrespondenceTruth(kmap, table, 2.0 if tolerance is None else tolerance)


#: File names a truth table is stored under beside a query (the dashboard's uploads).
TABLE_NAMES = ("truth.csv", "truth.npy")


def stored_table(folder: Path) -> Path | None:
    """The truth table stored in ``folder`` (one of :data:`TABLE_NAMES`), or None."""
    for name in TABLE_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def check_table(path: Path, query_frames: int | None = None) -> int:
    """The number of rows of the correspondence CSV or ``.npy`` at ``path``, checked against
    the query's frame count (the map is checked when a run reads it); InputError otherwise."""
    if path.suffix.lower() == ".npy":
        return len(read_vprbench_npy(path, query_frames))
    return len(read_correspondence_csv(path, query_frames))
