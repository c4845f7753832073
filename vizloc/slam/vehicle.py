"""Vehicle and sensor parameters of a drive folder: the ``vehicle.toml`` file.

Read with the standard library's ``tomllib``; every key is required except
``lidar.min_range_m`` (default 0.1) and the ``[stereo]`` table (all of its keys, or none).
Unknown keys are refused (they are usually typos), and every error names the key.

``vehicle.toml``::

    [wheels]
    diameter_left_m = 0.623        # wheel diameters
    diameter_right_m = 0.622
    ticks_per_revolution = 4096
    wheel_base_m = 1.52
    [lidar]
    x_m = 0.8                      # LiDAR pose on the body (x forward, y left, yaw CCW)
    y_m = 0.0
    yaw_rad = -1.5708
    angle_start_deg = -5.0         # beam i at start + i·step, in the LiDAR frame, up to end
    angle_end_deg = 185.0
    angle_step_deg = 0.666
    max_range_m = 80.0
    min_range_m = 0.1              # optional (default 0.1)
    [stereo]                       # optional table; see vizloc.slam.texture.StereoCamera
    fx_px, fy_px, cx_px, cy_px, baseline_m, width_px, height_px,
    x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad   (camera pose on the body)

LiDAR beams: beam i points at ``angle_start_deg + i · angle_step_deg`` in the LiDAR frame, for
``i = 0 … B−1`` with ``B = ⌊(end − start) / step⌋ + 1`` (the seed's −5° … 185° at 0.666° is
286 beams).

Reference: seed 001 ("Particle Filter SLAM: an academic project", sections IV and VI).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.errors import ConfigError, InputError
from vizloc.slam.texture import StereoCamera


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle and sensor parameters of ``vehicle.toml`` (tables ``wheels``, ``lidar``, ``stereo``)."""

    wheel_diameter_left_m: float
    wheel_diameter_right_m: float
    ticks_per_revolution: int
    wheel_base_m: float
    lidar_x_m: float
    lidar_y_m: float
    lidar_yaw_rad: float
    angle_start_deg: float
    angle_end_deg: float
    angle_step_deg: float
    max_range_m: float
    min_range_m: float = 0.1
    stereo: StereoCamera | None = None

    @property
    def beam_count(self) -> int:
        """Number of beams ``B``: start, start + step, … up to end (inclusive within 1e-6 step)."""
        span = (self.angle_end_deg - self.angle_start_deg) / self.angle_step_deg
        return int(np.floor(span + 1e-6)) + 1

    def beam_angles_rad(self) -> np.ndarray:
        """Beam angles ``(B,)`` in the LiDAR frame, counter-clockwise from its +x."""
        i = np.arange(self.beam_count, dtype=np.float64)
        return np.deg2rad(self.angle_start_deg + i * self.angle_step_deg)


_TOML_KEYS: dict[str, tuple[str, type]] = {
    "wheel_diameter_left_m": ("wheels.diameter_left_m", float),
    "wheel_diameter_right_m": ("wheels.diameter_right_m", float),
    "ticks_per_revolution": ("wheels.ticks_per_revolution", int),
    "wheel_base_m": ("wheels.wheel_base_m", float),
    "lidar_x_m": ("lidar.x_m", float),
    "lidar_y_m": ("lidar.y_m", float),
    "lidar_yaw_rad": ("lidar.yaw_rad", float),
    "angle_start_deg": ("lidar.angle_start_deg", float),
    "angle_end_deg": ("lidar.angle_end_deg", float),
    "angle_step_deg": ("lidar.angle_step_deg", float),
    "max_range_m": ("lidar.max_range_m", float),
    "min_range_m": ("lidar.min_range_m", float),
}
_POSITIVE = {
    "wheels.diameter_left_m",
    "wheels.diameter_right_m",
    "wheels.ticks_per_revolution",
    "wheels.wheel_base_m",
    "lidar.angle_step_deg",
    "lidar.max_range_m",
}


def _number(
    path: Path, table: dict[str, object], key: str, kind: type, default: float | None = None
) -> float | int:
    section, name = key.split(".")
    sub = table.get(section)
    if not isinstance(sub, dict) or name not in sub:
        if default is not None:
            return default
        raise InputError(path, f"missing key '{key}'")
    value = sub[name]
    ok = isinstance(value, int) if kind is int else isinstance(value, int | float)
    if isinstance(value, bool) or not ok:
        raise InputError(
            path,
            f"key '{key}' must be {'an integer' if kind is int else 'a number'}, got {value!r}",
        )
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond float range
        finite = False
    if not finite:
        raise InputError(path, f"key '{key}' must be finite, got {value!r}")
    if key in _POSITIVE and not value > 0:
        raise InputError(path, f"key '{key}' must be > 0, got {value!r}")
    return kind(value)


def read_vehicle_toml(path: Path) -> VehicleParams:
    """Parse ``vehicle.toml``; a missing or bad key raises :class:`InputError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "missing file")
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        m = re.search(r"line (\d+)", str(err))
        raise InputError(path, f"not valid TOML: {err}", int(m.group(1)) if m else None) from None
    except UnicodeDecodeError:
        raise InputError(path, "not UTF-8 text") from None
    known = {key for key, _ in _TOML_KEYS.values()} | {
        f"stereo.{f.name}" for f in fields(StereoCamera)
    }
    for section, sub in table.items():
        names = sub.keys() if isinstance(sub, dict) else [""]
        for name in names:
            key = f"{section}.{name}" if name else section
            if key not in known:
                raise InputError(path, f"unknown key '{key}' (a typo?)")
    values: dict[str, Any] = {
        f: _number(path, table, key, kind, 0.1 if f == "min_range_m" else None)
        for f, (key, kind) in _TOML_KEYS.items()
    }
    if values["angle_end_deg"] < values["angle_start_deg"]:
        raise InputError(path, "key 'lidar.angle_end_deg' must be ≥ 'lidar.angle_start_deg'")
    stereo = None
    if "stereo" in table:
        cam: dict[str, Any] = {}
        for f in fields(StereoCamera):
            kind = int if f.name in ("width_px", "height_px") else float
            cam[f.name] = _number(path, table, f"stereo.{f.name}", kind)
        try:
            stereo = StereoCamera(**cam)
        except ConfigError as err:
            raise InputError(path, f"key 'stereo.{err.field}': {err.reason}") from None
    return VehicleParams(**values, stereo=stereo)


def vehicle_toml_text(params: VehicleParams) -> str:
    """The ``vehicle.toml`` text of ``params`` (the inverse of :func:`read_vehicle_toml`)."""
    lines: list[str] = []
    section = ""
    for f, (key, kind) in _TOML_KEYS.items():
        sec, name = key.split(".")
        if sec != section:
            lines += ["", f"[{sec}]"] if lines else [f"[{sec}]"]
            section = sec
        lines.append(f"{name} = {kind(getattr(params, f))!r}")
    if params.stereo is not None:
        lines += ["", "[stereo]"]
        for field_ in fields(StereoCamera):
            kind = int if field_.name in ("width_px", "height_px") else float
            lines.append(f"{field_.name} = {kind(getattr(params.stereo, field_.name))!r}")
    return "\n".join(lines) + "\n"
