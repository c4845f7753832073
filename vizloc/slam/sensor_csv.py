"""Read a drive folder in the seed's sensor layout (encoders, gyro/FOG, LiDAR, stereo) as scans.

Folder format (every CSV has a header line, comma separated, times in seconds, strictly
increasing within a file; the sensors are *not* synchronous)::

    vehicle.toml        vehicle and sensor parameters (vizloc.slam.vehicle)
    encoder.csv         t_s,left_ticks,right_ticks           cumulative tick counts
    gyro.csv            t_s,droll_rad,dpitch_rad,dyaw_rad    increments since the previous row (FOG)
    lidar.csv           t_s,r_0,...,r_{B-1}                  ranges in metres, one scan per row
    truth.csv           t_s,x_m,y_m,yaw_rad                  optional: true body pose (simulated drives)
    stereo/stereo.csv   t_s,index                            optional: rectified pairs
    stereo/left/NNNNNN.png, stereo/right/NNNNNN.png          (NNNNNN = index, 6 digits)

``vehicle.toml`` is described in :mod:`vizloc.slam.vehicle`.

Synchronisation. The LiDAR is the master clock (the seed's "master file"): one
:class:`~vizloc.slam.types.ScanInput` per LiDAR row. Cumulative signals are interpolated
linearly in time: encoder ticks, the running sum of gyro ``dyaw_rad`` (0 at the first gyro row)
and the truth pose (yaw unwrapped). Between scans ``k−1`` and ``k`` the encoder and gyro row times
inside the interval split it into sub-steps; each sub-step's wheel distances and yaw change feed
the Euler model of :mod:`vizloc.slam.wheel_odometry`, and the interval's result is the body-frame
``odom_increment``. Before a sensor's first row and after its last the signal is held (no motion).
Files are streamed row by row; only one interval of encoder/gyro rows is in memory.

LiDAR beams are re-expressed from the LiDAR's origin to the body origin (``angles_rad`` then
vary per scan when the LiDAR is offset); no-return beams keep ``max_range_m`` along their
direction. Errors in the folder raise :class:`~vizloc.errors.InputError` with file and line;
header and vehicle errors at the call, row errors when iteration reaches the row.

Reference: seed 001 ("Particle Filter SLAM: an academic project", section IV).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vizloc.errors import ConfigError, InputError
from vizloc.slam.motion import wrap_angle
from vizloc.slam.types import ScanInput
from vizloc.slam.vehicle import VehicleParams, read_vehicle_toml
from vizloc.slam.wheel_odometry import (
    body_distance_m,
    encoder_yaw_change_rad,
    interval_increment,
    meters_per_tick,
    wheel_distances_m,
)

__all__ = [
    "SensorLogConfig",
    "SensorLogInfo",
    "VehicleParams",
    "read_sensor_log",
    "read_vehicle_toml",
    "stereo_frames",
]

ENCODER_COLUMNS = ("t_s", "left_ticks", "right_ticks")
GYRO_COLUMNS = ("t_s", "droll_rad", "dpitch_rad", "dyaw_rad")
TRUTH_COLUMNS = ("t_s", "x_m", "y_m", "yaw_rad")
STEREO_COLUMNS = ("t_s", "index")


def _open_csv(path: Path, columns: tuple[str, ...] | None) -> tuple[list[str], list[int]]:
    """Check the header of ``path``; return the header names and the indices of ``columns``."""
    if not path.is_file():
        raise InputError(path, "missing file")
    first = next(_lines(path), (1, ""))[1]
    header = [h.strip() for h in first.split(",")]
    if header == [""]:
        raise InputError(path, "empty file (expected a header line)", 1)
    if columns is None:
        return header, list(range(len(header)))
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(path, f"missing column '{missing[0]}' (header: {','.join(header)})", 1)
    return header, [header.index(c) for c in columns]


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(line number, stripped text)`` of a UTF-8 text file (a BOM is dropped), streamed."""
    line_no = 0
    with path.open(encoding="utf-8-sig") as fh:
        try:
            for line_no, line in enumerate(fh, start=1):
                yield line_no, line.strip()
        except UnicodeDecodeError:
            raise InputError(path, f"not UTF-8 text (near line {line_no + 1})") from None


def _rows(path: Path, index: list[int], n_fields: int) -> Iterator[tuple[int, float, np.ndarray]]:
    """Yield ``(line, t_s, values)`` with ``values`` the selected columns after ``t_s``."""
    last_t = -np.inf
    for line_no, text in _lines(path):
        if line_no == 1 or not text:
            continue
        parts = text.split(",")
        if len(parts) != n_fields:
            raise InputError(path, f"expected {n_fields} fields, got {len(parts)}", line_no)
        try:
            vals = np.array([parts[i] for i in index], dtype=np.float64)
        except ValueError:
            bad = next(p for p in (parts[i] for i in index) if not _is_float(p))
            raise InputError(path, f"bad number {bad.strip()!r}", line_no) from None
        t = float(vals[0])
        if not np.isfinite(t):
            raise InputError(path, f"time t_s is not finite: {parts[index[0]].strip()}", line_no)
        if t <= last_t:
            raise InputError(path, f"time {t} s does not increase (previous {last_t} s)", line_no)
        last_t = t
        yield line_no, t, vals[1:]


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class _Signal:
    """A cumulative signal read row by row, interpolated linearly at increasing query times."""

    def __init__(self, rows: Iterator[tuple[float, np.ndarray]]) -> None:
        self._rows = rows
        self._prev: tuple[float, np.ndarray] | None = None
        self._next = next(rows, None)

    def take(self, t_s: float) -> tuple[list[float], list[np.ndarray], np.ndarray]:
        """Rows with time in (previous query, ``t_s``) and the interpolated value at ``t_s``."""
        times: list[float] = []
        values: list[np.ndarray] = []
        while self._next is not None and self._next[0] <= t_s:
            self._prev = self._next
            if self._prev[0] < t_s:
                times.append(self._prev[0])
                values.append(self._prev[1])
            self._next = next(self._rows, None)
        return times, values, self._value_at(t_s)

    def _value_at(self, t_s: float) -> np.ndarray:
        if self._prev is None:
            if self._next is None:
                raise RuntimeError("empty signal")  # guarded by the caller
            return self._next[1]
        if self._next is None or self._prev[0] == t_s:
            return self._prev[1]
        (t0, v0), (t1, v1) = self._prev, self._next
        return v0 + (v1 - v0) * ((t_s - t0) / (t1 - t0))


def _cumulative_yaw(
    rows: Iterator[tuple[int, float, np.ndarray]],
) -> Iterator[tuple[float, np.ndarray]]:
    psi = None
    for _, t, v in rows:
        psi = 0.0 if psi is None else psi + float(v[2])
        yield t, np.array([psi])


def _unwrapped_truth(
    rows: Iterator[tuple[int, float, np.ndarray]],
) -> Iterator[tuple[float, np.ndarray]]:
    prev: float | None = None
    for _, t, v in rows:
        yaw = float(v[2]) if prev is None else prev + float(wrap_angle(float(v[2]) - prev))
        prev = yaw
        yield t, np.array([v[0], v[1], yaw])


def _plain(rows: Iterator[tuple[int, float, np.ndarray]]) -> Iterator[tuple[float, np.ndarray]]:
    for _, t, v in rows:
        yield t, v


@dataclass(frozen=True)
class SensorLogConfig:
    """How a drive folder is read. ``yaw_source``: ``"gyro"`` (the seed's FOG) or ``"encoders"``."""

    yaw_source: str = "gyro"
    count_scans_max_bytes: int = 64_000_000

    def __post_init__(self) -> None:
        if self.yaw_source not in ("gyro", "encoders"):
            raise ConfigError(
                "yaw_source", f"must be 'gyro' or 'encoders', got {self.yaw_source!r}"
            )


@dataclass(frozen=True)
class SensorLogInfo:
    """What a drive folder holds. ``beam_angles_rad`` ``(B,)`` is in the LiDAR frame."""

    folder: Path
    vehicle: VehicleParams
    beam_angles_rad: np.ndarray
    n_scans: int | None
    has_truth: bool
    has_stereo: bool


def _count_rows(path: Path, max_bytes: int) -> int | None:
    if path.stat().st_size > max_bytes:
        return None
    with path.open("rb") as fh:
        return sum(1 for line in fh if line.strip()) - 1


def read_sensor_log(
    folder: Path, cfg: SensorLogConfig | None = None
) -> tuple[Iterator[ScanInput], SensorLogInfo]:
    """Open a drive folder; return a lazy iterator of synchronised scans and the folder's info."""
    cfg = cfg or SensorLogConfig()
    folder = Path(folder)
    vehicle = read_vehicle_toml(folder / "vehicle.toml")
    n_beams = vehicle.beam_count
    lidar_path = folder / "lidar.csv"
    header, _ = _open_csv(lidar_path, ("t_s",))
    if header[0] != "t_s" or len(header) != n_beams + 1:
        raise InputError(
            lidar_path,
            f"header must be t_s and {n_beams} range columns (from vehicle.toml), "
            f"got {len(header)} columns",
            1,
        )
    enc_path, gyro_path = folder / "encoder.csv", folder / "gyro.csv"
    enc_header, enc_idx = _open_csv(enc_path, ENCODER_COLUMNS)
    gyro_header, gyro_idx = _open_csv(gyro_path, GYRO_COLUMNS)
    truth_path = folder / "truth.csv"
    has_truth = truth_path.is_file()
    truth_header, truth_idx = _open_csv(truth_path, TRUTH_COLUMNS) if has_truth else ([], [])
    info = SensorLogInfo(
        folder=folder,
        vehicle=vehicle,
        beam_angles_rad=vehicle.beam_angles_rad(),
        n_scans=_count_rows(lidar_path, cfg.count_scans_max_bytes),
        has_truth=has_truth,
        has_stereo=(folder / "stereo" / "stereo.csv").is_file(),
    )

    def scans() -> Iterator[ScanInput]:
        enc = _Signal(_plain(_rows(enc_path, enc_idx, len(enc_header))))
        gyro = _Signal(_cumulative_yaw(_rows(gyro_path, gyro_idx, len(gyro_header))))
        truth = (
            _Signal(_unwrapped_truth(_rows(truth_path, truth_idx, len(truth_header))))
            if has_truth
            else None
        )
        for sig, path in ((enc, enc_path), (gyro, gyro_path), (truth, truth_path)):
            if sig is not None and sig._next is None:
                raise InputError(path, "no data rows", 2)
        m_l = meters_per_tick(vehicle.wheel_diameter_left_m, vehicle.ticks_per_revolution)
        m_r = meters_per_tick(vehicle.wheel_diameter_right_m, vehicle.ticks_per_revolution)
        a_lidar = vehicle.beam_angles_rad()
        cos_a, sin_a = np.cos(a_lidar), np.sin(a_lidar)
        cy, sy = np.cos(vehicle.lidar_yaw_rad), np.sin(vehicle.lidar_yaw_rad)
        invalid_angles = wrap_angle(a_lidar + vehicle.lidar_yaw_rad).astype(np.float32)
        prev: tuple[float, np.ndarray, np.ndarray] | None = None
        index = 0
        for _, t, ranges in _rows(lidar_path, list(range(n_beams + 1)), n_beams + 1):
            te, ve, enc_t = enc.take(t)
            tg, vg, psi_t = gyro.take(t)
            if prev is None:
                increment = np.zeros(3)
            else:
                t0, enc0, psi0 = prev
                t_enc = np.array([t0, *te, t])
                ticks = np.array([enc0, *ve, enc_t])  # (n, 2)
                t_gyro = np.array([t0, *tg, t])
                psi = np.concatenate([psi0, *vg, psi_t])  # (n,)
                t_all = np.union1d(t_enc, t_gyro)
                dl, dr = wheel_distances_m(
                    np.interp(t_all, t_enc, ticks[:, 0]),
                    np.interp(t_all, t_enc, ticks[:, 1]),
                    m_l,
                    m_r,
                )
                if cfg.yaw_source == "gyro":
                    dyaw = np.diff(np.interp(t_all, t_gyro, psi))
                else:
                    dyaw = encoder_yaw_change_rad(dl, dr, vehicle.wheel_base_m)
                increment = interval_increment(body_distance_m(dl, dr), dyaw)
            prev = (t, enc_t, psi_t)
            valid = (
                np.isfinite(ranges)
                & (ranges > vehicle.min_range_m)
                & (ranges < vehicle.max_range_m)
            )
            r = np.where(valid, ranges, 0.0)
            px = vehicle.lidar_x_m + cy * r * cos_a - sy * r * sin_a
            py = vehicle.lidar_y_m + sy * r * cos_a + cy * r * sin_a
            ranges_b = np.where(valid, np.hypot(px, py), vehicle.max_range_m).astype(np.float32)
            angles_b = np.where(valid, np.arctan2(py, px), invalid_angles).astype(np.float32)
            truth_pose = None
            if truth is not None:
                tp = truth.take(t)[2]
                truth_pose = (float(tp[0]), float(tp[1]), float(wrap_angle(tp[2])))
            yield ScanInput(
                index=index,
                t_s=t,
                odom_increment=increment,
                ranges_m=ranges_b,
                angles_rad=angles_b,
                valid=valid,
                max_range_m=vehicle.max_range_m,
                truth_pose=truth_pose,
            )
            index += 1

    return scans(), info


def stereo_frames(folder: Path) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """Yield ``(t_s, left, right)`` of ``folder/stereo``; images ``(H, W, 3)`` uint8 RGB."""
    base = Path(folder) / "stereo"
    csv_path = base / "stereo.csv"
    header, idx = _open_csv(csv_path, STEREO_COLUMNS)
    for line_no, t, vals in _rows(csv_path, idx, len(header)):
        if vals[0] != np.floor(vals[0]) or vals[0] < 0:
            raise InputError(
                csv_path, f"index must be a non-negative integer, got {vals[0]}", line_no
            )
        name = f"{int(vals[0]):06d}.png"
        pair = []
        for side in ("left", "right"):
            img_path = base / side / name
            img = cv2.imread(str(img_path), cv2.IMREAD_COLOR) if img_path.is_file() else None
            if img is None:
                raise InputError(csv_path, f"image {img_path} missing or unreadable", line_no)
            pair.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        if pair[0].shape != pair[1].shape:
            raise InputError(csv_path, f"left and right {name} differ in size", line_no)
        yield t, pair[0], pair[1]
