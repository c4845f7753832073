"""Streamed readers of 2-D laser logs, each yielding :class:`~vizloc.slam.types.ScanInput`.

Formats
-------
CARMEN (``.log`` or ``.log.gz``, one message per line, whitespace separated; Radish / CARMEN
logger format):

* ``FLASER n r_1 … r_n x y θ odom_x odom_y odom_θ ipc_timestamp hostname logger_timestamp``.
  Beam ``i`` points at ``−π/2 + i·π/n`` for 180 beams, ``−π/2 + i·π/360`` for 360/361 (0.5°),
  in general ``−fov/2 + i·fov/n`` with ``fov = π``. ``(x, y, θ)`` is the laser pose.
* ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 … r_n
  m e_1 … e_m laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv fwd_safety side_safety
  turn_axis ipc_timestamp hostname logger_timestamp``; beam ``i`` at ``start_angle + i·resolution``.
* ``ODOM x y θ tv rv accel ipc_timestamp hostname logger_timestamp``: checked, counted, and
  otherwise unused (the laser messages carry the odometry pose at scan time).
* Everything else (``PARAM``, ``NEFF``, ``SYNC``, ``RLASER``, ``TRUEPOS``, ``#`` comments) is skipped.

The increment of scan ``k`` is ``between(odom_{k−1}, odom_k)``. In a *corrected* log (file name
containing ``corrected``) the laser pose is the near ground truth and is passed as
``truth_pose``; its odometry equals the truth, so :func:`add_odometry_noise` can perturb it.
Ranges ≥ ``no_return_m`` (default 30 m; the logs write 50–81.9 m for "no return") are invalid.
A timestamp that does not increase is replaced by the previous one + 1 ms (line order).

Intel raw (``.npz``, converted from the MRPT rawlog, see ``shared/data/SOURCES.md`` §4): keys
``ranges`` (T, B) float32, ``valid`` (T, B) uint8, ``odom_increment`` (T, 3) with row ``k`` the
motion from scan ``k`` to ``k+1``, ``beam_angles`` (B,), ``max_range``. Scan ``k``'s increment
is therefore row ``k−1``. Truth, where known, comes from ``raw_scan_to_corrected_pose_matches.csv``
beside the npz (header ``raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,
carmen_timestamp_s``; any CSV whose header names ``raw_scan_index,x_m,y_m,theta_rad`` will do,
:func:`read_truth_matches`).

A folder is the seed's CSV sensor layout, read by :func:`vizloc.slam.sensor_csv.read_sensor_log`.

Every reader raises :class:`~vizloc.errors.InputError` naming the file and line.
"""

from __future__ import annotations

import csv
import gzip
import io
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

import numpy as np

from vizloc.errors import ConfigError, InputError
from vizloc.slam.motion import between
from vizloc.slam.types import ScanInput

MATCHES_CSV = "raw_scan_to_corrected_pose_matches.csv"


@dataclass(frozen=True)
class LogInfo:
    """What a reader knows about a log before streaming it.

    ``kind``: ``"carmen"``, ``"intel_raw"`` or ``"sensor_csv"``; ``n_scans``: None when only
    streaming finds out; ``truth``: whether scans carry ``truth_pose`` (all or some).
    """

    path: str
    kind: str
    n_scans: int | None
    truth: bool
    beams: int | None = None
    max_range_m: float | None = None


def _open_text(path: Path) -> IO[str]:
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _floats(path: Path, line_no: int, tokens: list[str], what: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise InputError(path, f"{what}: {bad!r} is not a number", line_no) from None
    if not np.all(np.isfinite(values)):
        raise InputError(path, f"{what}: non-finite value", line_no)
    return values


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _fov_angles(n: int) -> np.ndarray:
    step = np.pi / 360.0 if n in (360, 361) else np.pi / n
    return (-np.pi / 2 + np.arange(n) * step).astype(np.float32)


def _parse_flaser(
    path: Path, line_no: int, p: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    if len(p) < 2:
        raise InputError(path, "FLASER without a beam count", line_no)
    try:
        n = int(p[1])
    except ValueError:
        raise InputError(path, f"FLASER beam count {p[1]!r} is not an integer", line_no) from None
    if n <= 0:
        raise InputError(path, f"FLASER beam count must be > 0, got {n}", line_no)
    if len(p) < 2 + n + 7:
        raise InputError(
            path, f"FLASER with {n} beams needs {n + 9} fields or more, got {len(p)}", line_no
        )
    ranges = _floats(path, line_no, p[2 : 2 + n], "FLASER range")
    pose = _floats(path, line_no, p[2 + n : 5 + n], "FLASER pose")
    odom = _floats(path, line_no, p[5 + n : 8 + n], "FLASER odometry")
    ts = _floats(path, line_no, p[8 + n : 9 + n], "FLASER timestamp")[0]
    return ranges, _fov_angles(n), pose, odom, float(ts)


def _parse_robotlaser(
    path: Path, line_no: int, p: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    if len(p) < 10:
        raise InputError(path, "ROBOTLASER1 too short", line_no)
    head = _floats(path, line_no, p[2:8], "ROBOTLASER1 header")
    start, res = head[0], head[2]
    try:
        n = int(p[8])
        m = int(p[9 + n])
    except (ValueError, IndexError):
        raise InputError(
            path, "ROBOTLASER1 beam or remission count is not an integer", line_no
        ) from None
    if n <= 0 or m < 0:
        raise InputError(path, f"ROBOTLASER1 counts must be > 0, got {n} beams", line_no)
    tail = 10 + n + m
    if len(p) < tail + 13:
        raise InputError(
            path, f"ROBOTLASER1 needs {tail + 13} fields or more, got {len(p)}", line_no
        )
    ranges = _floats(path, line_no, p[9 : 9 + n], "ROBOTLASER1 range")
    laser = _floats(path, line_no, p[tail : tail + 3], "ROBOTLASER1 laser pose")
    ts = _floats(path, line_no, p[tail + 11 : tail + 12], "ROBOTLASER1 timestamp")[0]
    angles = (start + np.arange(n) * res).astype(np.float32)
    return ranges, angles, laser, laser, float(ts)


def read_carmen(
    path: str | Path, no_return_m: float = 30.0, poses_are_truth: bool | None = None
) -> Iterator[ScanInput]:
    """Stream the laser scans of a CARMEN log (plain or gzip), see the module docstring."""
    path = Path(path)
    if no_return_m <= 0 or not np.isfinite(no_return_m):
        raise ConfigError("no_return_m", f"must be a finite number > 0, got {no_return_m!r}")
    truth = "corrected" in path.name if poses_are_truth is None else poses_are_truth
    index = 0
    prev_odom: np.ndarray | None = None
    prev_t = -np.inf
    line_no = 0
    try:
        with _open_text(path) as fh:
            for line_no, line in enumerate(fh, start=1):
                p = line.split()
                if not p:
                    continue
                kind = p[0]
                if kind == "FLASER":
                    ranges, angles, pose, odom, ts = _parse_flaser(path, line_no, p)
                elif kind == "ROBOTLASER1":
                    ranges, angles, pose, odom, ts = _parse_robotlaser(path, line_no, p)
                elif kind == "ODOM":
                    if len(p) < 8:
                        raise InputError(path, f"ODOM needs 9 fields, got {len(p)}", line_no)
                    _floats(path, line_no, p[1:8], "ODOM")
                    continue
                else:
                    continue
                inc = np.zeros(3) if prev_odom is None else between(prev_odom, odom)
                prev_odom = odom
                t_s = ts if ts > prev_t else prev_t + 1e-3
                prev_t = t_s
                valid = (ranges > 0) & (ranges < no_return_m)
                yield ScanInput(
                    index=index,
                    t_s=float(t_s),
                    odom_increment=inc,
                    ranges_m=ranges.astype(np.float32),
                    angles_rad=angles,
                    valid=valid,
                    max_range_m=float(no_return_m),
                    truth_pose=(float(pose[0]), float(pose[1]), float(pose[2])) if truth else None,
                )
                index += 1
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise InputError(
            path, f"cannot read the log: {exc}", line_no + 1 if line_no else None
        ) from None
    if index == 0:
        raise InputError(path, "no FLASER or ROBOTLASER1 scans in the log")


TRUTH_COLUMNS = ("raw_scan_index", "x_m", "y_m", "theta_rad")  # what a truth CSV must name


def read_truth_matches(path: str | Path, n_scans: int) -> dict[int, tuple[float, float, float]]:
    """Sparse truth ``{raw_scan_index: (x_m, y_m, yaw_rad)}`` from a truth CSV.

    The header names the columns (in any order): ``raw_scan_index``, ``x_m``, ``y_m`` and
    ``theta_rad`` are needed, others (the matches file's ``corrected_flaser_index`` and
    ``carmen_timestamp_s``) are ignored. A scan index appears at most once and lies in
    ``0 … n_scans − 1``. Errors name the file and line.
    """
    path = Path(path)
    out: dict[int, tuple[float, float, float]] = {}
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise InputError(path, f"not UTF-8 text (byte {exc.start})", line) from None
    line_no = 1
    try:
        with io.StringIO(text, newline="") as fh:
            rows = csv.reader(fh)
            header = next(rows, None)
            cols = [h.strip() for h in header] if header is not None else []
            missing = [c for c in TRUTH_COLUMNS if c not in cols]
            if missing:
                raise InputError(
                    path,
                    f"header must name {', '.join(TRUTH_COLUMNS)} (missing {', '.join(missing)}; "
                    f"got {','.join(cols) or 'nothing'})",
                    1,
                )
            at = [cols.index(c) for c in TRUTH_COLUMNS]
            seen: dict[int, int] = {}
            for line_no, row in enumerate(rows, start=2):
                if not row:
                    continue
                if len(row) != len(cols):
                    raise InputError(path, f"expected {len(cols)} fields, got {len(row)}", line_no)
                try:
                    k = int(row[at[0]])
                except ValueError:
                    raise InputError(
                        path, f"raw_scan_index {row[at[0]]!r} is not an integer", line_no
                    ) from None
                x, y, th = _floats(path, line_no, [row[i] for i in at[1:]], "pose")
                if not 0 <= k < n_scans:
                    raise InputError(path, f"raw_scan_index {k} outside 0…{n_scans - 1}", line_no)
                if k in seen:
                    raise InputError(
                        path, f"raw_scan_index {k} appears twice (also line {seen[k]})", line_no
                    )
                seen[k] = line_no
                out[k] = (float(x), float(y), float(th))
    except csv.Error as exc:
        raise InputError(path, f"not a CSV file ({exc})", line_no) from None
    return out


def _load_intel(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise InputError(path, "not an npz archive (a single .npy array)")
            data = {k: np.asarray(z[k]) for k in z.files}
    except (
        OSError,
        ValueError,
        EOFError,
        zlib.error,
        zipfile.BadZipFile,
        NotImplementedError,
    ) as exc:
        raise InputError(path, f"not a readable npz: {exc}") from None
    for key in ("ranges", "valid", "odom_increment", "beam_angles", "max_range"):
        if key not in data:
            raise InputError(path, f"missing array {key!r} (keys: {sorted(data)})")
        kind = data[key].dtype.kind
        if kind not in "fiub" or (key != "valid" and kind == "b"):
            raise InputError(path, f"{key!r} must hold real numbers, got dtype {data[key].dtype}")
    t, b = data["ranges"].shape if data["ranges"].ndim == 2 else (0, 0)
    if data["ranges"].ndim != 2 or t == 0 or b == 0:
        raise InputError(
            path, f"'ranges' must be (T, B) with T > 0 and B > 0, got {data['ranges'].shape}"
        )
    expect = {"valid": (t, b), "odom_increment": (t, 3), "beam_angles": (b,), "max_range": ()}
    for key, shape in expect.items():
        if data[key].shape != shape:
            raise InputError(path, f"{key!r} must have shape {shape}, got {data[key].shape}")
    for key in ("odom_increment", "beam_angles"):
        bad = ~np.isfinite(data[key])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise InputError(path, f"{key!r} row {row} is not finite")
    max_range = float(data["max_range"])
    if not (np.isfinite(max_range) and max_range > 0):
        raise InputError(path, f"'max_range' must be a finite number > 0, got {max_range}")
    return data


def intel_raw_info(path: str | Path) -> LogInfo:
    """:class:`LogInfo` of an Intel raw npz (reads the header arrays)."""
    path = Path(path)
    data = _load_intel(path)
    t, b = data["ranges"].shape
    has_truth = (path.parent / MATCHES_CSV).is_file()
    return LogInfo(str(path), "intel_raw", int(t), has_truth, int(b), float(data["max_range"]))


def read_intel_raw(path: str | Path, truth_csv: str | Path | None = None) -> Iterator[ScanInput]:
    """Stream the scans of the Intel raw npz; truth from ``truth_csv`` (default: beside it)."""
    path = Path(path)
    data = _load_intel(path)
    t = data["ranges"].shape[0]
    csv_path = Path(truth_csv) if truth_csv is not None else path.parent / MATCHES_CSV
    truth = read_truth_matches(csv_path, t) if csv_path.is_file() else {}
    ranges = data["ranges"].astype(np.float32)
    max_range = float(data["max_range"])
    valid = data["valid"].astype(bool) & np.isfinite(ranges) & (ranges > 0) & (ranges < max_range)
    angles = data["beam_angles"].astype(np.float32)
    inc = data["odom_increment"].astype(np.float64)
    dt = 0.0625
    for k in range(t):
        yield ScanInput(
            index=k,
            t_s=k * dt,
            odom_increment=np.zeros(3) if k == 0 else inc[k - 1].copy(),
            ranges_m=ranges[k],
            angles_rad=angles,
            valid=valid[k],
            max_range_m=max_range,
            truth_pose=truth.get(k),
        )


def add_odometry_noise(
    scans: Iterator[ScanInput], sigma_xy_m: float, sigma_yaw_rad: float, rng: np.random.Generator
) -> Iterator[ScanInput]:
    """Perturb each increment (scan 0 excepted) by ``N(0, σ_xy²)`` on dx, dy and ``N(0, σ_yaw²)``
    on dyaw, independently per scan, drawn from ``rng`` in scan order."""
    if not (np.isfinite(sigma_xy_m) and sigma_xy_m >= 0):
        raise ConfigError("odometry_noise.sigma_xy_m", f"must be ≥ 0, got {sigma_xy_m!r}")
    if not (np.isfinite(sigma_yaw_rad) and sigma_yaw_rad >= 0):
        raise ConfigError("odometry_noise.sigma_yaw_rad", f"must be ≥ 0, got {sigma_yaw_rad!r}")
    scale = np.array([sigma_xy_m, sigma_xy_m, sigma_yaw_rad])
    for scan in scans:
        eps = rng.standard_normal(3) * scale
        if scan.index == 0:
            yield scan
        else:
            yield replace(scan, odom_increment=np.asarray(scan.odom_increment) + eps)


def open_log(path: str | Path, no_return_m: float = 30.0) -> tuple[Iterator[ScanInput], LogInfo]:
    """Open any supported log: a folder (seed CSV layout), an ``.npz`` (Intel raw) or CARMEN."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir():
        from vizloc.slam import sensor_csv  # the teammate's reader of the seed's CSV layout

        scans, sinfo = sensor_csv.read_sensor_log(path)
        n_beams = int(np.asarray(sinfo.beam_angles_rad).shape[0])
        info = LogInfo(str(path), "sensor_csv", sinfo.n_scans, sinfo.has_truth, n_beams)
        return scans, info
    if path.suffix == ".npz":
        return read_intel_raw(path), intel_raw_info(path)
    truth = "corrected" in path.name
    return read_carmen(path, no_return_m=no_return_m), LogInfo(
        str(path), "carmen", None, truth, None, no_return_m
    )
