"""Geo-reference tracks, WGS84 ↔ local ENU metres, and the mapped route as a polyline.

Reading and writing track files (CSV, GPX): :mod:`vizloc.io.trackio`.

ENU
---
Exact, via Earth-centred Earth-fixed coordinates on the WGS84 ellipsoid
(a = 6 378 137 m, f = 1/298.257223563)::

    N(φ) = a / sqrt(1 - e² sin²φ)
    X = (N + h) cos φ cos λ,  Y = (N + h) cos φ sin λ,  Z = (N (1 - e²) + h) sin φ
    [e n u]ᵀ = R(φ0, λ0) ([X Y Z] - [X0 Y0 Z0])ᵀ,
    R = [[-sin λ0, cos λ0, 0],
         [-sin φ0 cos λ0, -sin φ0 sin λ0, cos φ0],
         [ cos φ0 cos λ0,  cos φ0 sin λ0, sin φ0]]

The inverse ECEF → geodetic uses the fixed-point iteration φ ← atan2(Z + e² N(φ) sin φ, p),
p = sqrt(X² + Y²), which contracts by ≈ e² per step (8 steps reach < 1e-15 rad near the
surface), and h = p cos φ + Z sin φ - a sqrt(1 - e² sin²φ), valid at the poles too.
Reference: B. Hofmann-Wellenhof et al., *GNSS — Global Navigation Satellite Systems* (2008),
§10.2; NIMA TR8350.2 (WGS84 constants).

Interpolation at frame times
----------------------------
:func:`track_positions_at` interpolates linearly by the ``frame`` column where the track has
one, else by ``t_s``. Frames outside the track's span raise :class:`InputError` (a query video
longer than its GPS log gives no ground truth there) unless ``clamp=True`` is passed, which
holds the first / last position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vizloc.errors import ConfigError, InputError

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

__all__ = [
    "Route",
    "Track",
    "arc_length",
    "ecef_to_wgs84",
    "enu_to_wgs84",
    "lat_lon_at",
    "spaced_track",
    "track_positions_at",
    "wgs84_to_ecef",
    "wgs84_to_enu",
]


# --------------------------------------------------------------------------- WGS84 / ENU
def wgs84_to_ecef(
    lat_deg: np.ndarray | float, lon_deg: np.ndarray | float, alt_m: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic → ECEF metres. Inputs broadcast together; returns ``(X, Y, Z)`` arrays."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    h = np.asarray(alt_m, dtype=np.float64)
    sin_lat = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sin_lat
    return x, y, z


def ecef_to_wgs84(
    x_m: np.ndarray | float, y_m: np.ndarray | float, z_m: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF metres → geodetic ``(lat_deg, lon_deg, alt_m)`` (iteration in the module doc)."""
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    z = np.asarray(z_m, dtype=np.float64)
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(8):
        sin_lat = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
        lat = np.arctan2(z + WGS84_E2 * n * sin_lat, p)
    sin_lat = np.sin(lat)
    h = p * np.cos(lat) + z * sin_lat - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    return np.degrees(lat), np.degrees(lon), h


def _enu_rotation(origin_lat_deg: float, origin_lon_deg: float) -> np.ndarray:
    """``(3, 3)`` rotation taking ECEF differences to (east, north, up)."""
    lat0, lon0 = math.radians(origin_lat_deg), math.radians(origin_lon_deg)
    sl, cl = math.sin(lat0), math.cos(lat0)
    so, co = math.sin(lon0), math.cos(lon0)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def wgs84_to_enu(
    lat_deg: np.ndarray | float,
    lon_deg: np.ndarray | float,
    alt_m: np.ndarray | float,
    origin_lat_deg: float,
    origin_lon_deg: float,
    origin_alt_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic → local east/north/up metres about the origin (exact, via ECEF).

    Inputs broadcast together (e.g. ``(K,)`` each); returns ``(e, n, u)`` of that shape.
    """
    x, y, z = wgs84_to_ecef(lat_deg, lon_deg, alt_m)
    x0, y0, z0 = wgs84_to_ecef(origin_lat_deg, origin_lon_deg, origin_alt_m)
    d = np.stack(np.broadcast_arrays(x - x0, y - y0, z - z0), axis=-1)  # (..., 3)
    enu = d @ _enu_rotation(origin_lat_deg, origin_lon_deg).T
    return enu[..., 0], enu[..., 1], enu[..., 2]


def enu_to_wgs84(
    e_m: np.ndarray | float,
    n_m: np.ndarray | float,
    u_m: np.ndarray | float,
    origin_lat_deg: float,
    origin_lon_deg: float,
    origin_alt_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`wgs84_to_enu`: returns ``(lat_deg, lon_deg, alt_m)``."""
    enu = np.stack(
        np.broadcast_arrays(
            np.asarray(e_m, dtype=np.float64),
            np.asarray(n_m, dtype=np.float64),
            np.asarray(u_m, dtype=np.float64),
        ),
        axis=-1,
    )
    d = enu @ _enu_rotation(origin_lat_deg, origin_lon_deg)  # R is orthonormal: R⁻¹ = Rᵀ
    x0, y0, z0 = wgs84_to_ecef(origin_lat_deg, origin_lon_deg, origin_alt_m)
    return ecef_to_wgs84(d[..., 0] + x0, d[..., 1] + y0, d[..., 2] + z0)


# --------------------------------------------------------------------------- Track
def _frozen(a: np.ndarray | None, dtype: type) -> np.ndarray | None:
    if a is None:
        return None
    out: np.ndarray = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Track:
    """A geo-referenced trajectory, K points (arrays are read-only).

    Attributes
    ----------
    t_s: ``(K,)`` seconds, strictly increasing, or None.
    frame: ``(K,)`` int frame indices, strictly increasing, or None.
    xy_m: ``(K, 2)`` local metres (ENU east/north about ``origin_lat_lon_deg`` for lat/lon).
    lat_lon_deg: ``(K, 2)`` WGS84 degrees, or None for metre tracks.
    yaw_rad: ``(K,)`` heading counter-clockwise from +x, or None.
    origin_lat_lon_deg: ENU origin (the first point), or None.
    alt_m: ``(K,)`` altitude where the file had it, else None.
    path: the file it came from (for error messages), or None.
    """

    t_s: np.ndarray | None
    frame: np.ndarray | None
    xy_m: np.ndarray
    lat_lon_deg: np.ndarray | None = None
    yaw_rad: np.ndarray | None = None
    origin_lat_lon_deg: tuple[float, float] | None = None
    alt_m: np.ndarray | None = None
    path: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _frozen(self.t_s, np.float64))
        object.__setattr__(self, "frame", _frozen(self.frame, np.int64))
        object.__setattr__(self, "xy_m", _frozen(self.xy_m, np.float64))
        object.__setattr__(self, "lat_lon_deg", _frozen(self.lat_lon_deg, np.float64))
        object.__setattr__(self, "yaw_rad", _frozen(self.yaw_rad, np.float64))
        object.__setattr__(self, "alt_m", _frozen(self.alt_m, np.float64))

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])


# --------------------------------------------------------------------------- interpolation
def _interp_keys(
    track: Track, frame_index: np.ndarray, t_s: np.ndarray, clamp: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Pick the key (frame or time) and check the span; returns ``(xp (K,), x (F,))``."""
    if track.frame is not None:
        xp, x, what, unit = (
            track.frame.astype(np.float64),
            frame_index.astype(np.float64),
            "frame",
            "",
        )
    elif track.t_s is not None:
        xp, x, what, unit = track.t_s, t_s.astype(np.float64), "t", " s"
    else:
        raise InputError(track.path or "<track>", "track has neither times nor frame indices")
    if not clamp:
        # Frame times computed as index / fps carry rounding error: allow 1 µs (or 1e-9 frame).
        slack = 1e-9 if track.frame is not None else 1e-6
        outside = np.flatnonzero((x < xp[0] - slack) | (x > xp[-1] + slack))
        if outside.size:
            k = int(outside[0])
            raise InputError(
                track.path or "<track>",
                f"frame {int(frame_index[k])} ({what}={x[k]:g}{unit}) is outside the track's "
                f"span [{xp[0]:g}, {xp[-1]:g}]{unit}; pass clamp=True to hold the end points",
            )
    return xp, x


def track_positions_at(
    track: Track, frame_index: np.ndarray, t_s: np.ndarray, *, clamp: bool = False
) -> np.ndarray:
    """``(F, 2)`` track x/y at frames ``frame_index (F,)`` taken at times ``t_s (F,)``.

    Linear interpolation by frame index when the track has a ``frame`` column, else by time.
    Outside the span: :class:`InputError`, or the end point with ``clamp=True``.
    """
    xp, x = _interp_keys(track, np.asarray(frame_index), np.asarray(t_s), clamp)
    return np.stack([np.interp(x, xp, track.xy_m[:, 0]), np.interp(x, xp, track.xy_m[:, 1])], 1)


def lat_lon_at(
    track: Track, frame_index: np.ndarray, t_s: np.ndarray, *, clamp: bool = False
) -> np.ndarray:
    """``(F, 2)`` WGS84 degrees at the frames, like :func:`track_positions_at`.

    Longitude is unwrapped before interpolating, so a track crossing ±180° stays correct.
    """
    if track.lat_lon_deg is None:
        raise InputError(track.path or "<track>", "track has no lat/lon (it is in metres)")
    xp, x = _interp_keys(track, np.asarray(frame_index), np.asarray(t_s), clamp)
    lon_u = np.degrees(np.unwrap(np.radians(track.lat_lon_deg[:, 1])))
    lat = np.interp(x, xp, track.lat_lon_deg[:, 0])
    lon = (np.interp(x, xp, lon_u) + 180.0) % 360.0 - 180.0
    return np.stack([lat, lon], axis=1)


def spaced_track(n_frames: int, spacing_m: float) -> Track:
    """Frames ``0..n-1`` equally spaced along +x (image sets with frame-index ground truth)."""
    if n_frames < 2:
        raise ConfigError("n_frames", f"need at least 2 frames, got {n_frames}")
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise ConfigError("spacing_m", f"must be a positive number of metres, got {spacing_m}")
    x = np.arange(n_frames, dtype=np.float64) * spacing_m
    return Track(
        t_s=None,
        frame=np.arange(n_frames),
        xy_m=np.stack([x, np.zeros_like(x)], axis=1),
        yaw_rad=np.zeros(n_frames),
    )


def arc_length(xy_m: np.ndarray) -> np.ndarray:
    """``(K,)`` cumulative distance along the polyline ``xy_m (K, 2)``, starting at 0."""
    xy = np.asarray(xy_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ConfigError("xy_m", f"expected shape (K, 2), got {xy.shape}")
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


# --------------------------------------------------------------------------- Route
class Route:
    """The mapped route: a polyline through the key frames' positions, immutable.

    ``s_m (K,)`` is the arc length at each vertex. Positions along the route are
    interpolated linearly; arguments beyond ``[0, length_m]`` are clamped.
    """

    __slots__ = ("_heading", "s_m", "xy_m")

    s_m: np.ndarray
    xy_m: np.ndarray
    _heading: np.ndarray

    def __init__(self, xy_m: np.ndarray) -> None:
        xy = np.array(xy_m, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
            raise ConfigError("xy_m", f"a route needs (K >= 2, 2) positions, got {xy.shape}")
        if not np.isfinite(xy).all():
            raise ConfigError("xy_m", "route positions must be finite")
        s = arc_length(xy)
        if s[-1] <= 0:
            raise ConfigError("xy_m", "route has zero length (all positions equal)")
        d = np.diff(xy, axis=0)
        seg_len = np.hypot(d[:, 0], d[:, 1])
        heading = np.arctan2(d[:, 1], d[:, 0])
        # zero-length segments take the heading of the nearest real one (forward, then back)
        real = seg_len > 0
        idx = np.where(real, np.arange(len(real)), -1)
        idx = np.maximum.accumulate(idx)
        first = int(np.flatnonzero(real)[0])
        idx[idx < 0] = first
        heading = heading[idx]
        for name, arr in (("xy_m", xy), ("s_m", s), ("_heading", heading)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("Route is immutable")

    @property
    def length_m(self) -> float:
        """Total arc length in metres."""
        return float(self.s_m[-1])

    def point_at(self, s_m: np.ndarray) -> np.ndarray:
        """``(N, 2)`` positions at arc lengths ``s_m (N,)`` (clamped to the route)."""
        s = np.clip(np.asarray(s_m, dtype=np.float64), 0.0, self.length_m)
        return np.stack(
            [np.interp(s, self.s_m, self.xy_m[:, 0]), np.interp(s, self.s_m, self.xy_m[:, 1])], -1
        )

    def heading_at(self, s_m: np.ndarray) -> np.ndarray:
        """``(N,)`` yaw_rad of the segment containing each arc length (clamped)."""
        s = np.asarray(s_m, dtype=np.float64)
        seg = np.clip(np.searchsorted(self.s_m, s, side="right") - 1, 0, len(self._heading) - 1)
        return self._heading[seg]

    def project(self, xy_m: np.ndarray, *, chunk: int = 4_000_000) -> np.ndarray:
        """``(N,)`` arc length of the closest point of the polyline to each of ``xy_m (N, 2)``.

        Vectorised over points × segments, in chunks of about ``chunk`` pairs.
        """
        pts = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        a = self.xy_m[:-1]  # (M, 2)
        ab = np.diff(self.xy_m, axis=0)  # (M, 2)
        ab2 = np.maximum((ab**2).sum(1), 1e-300)  # (M,)
        seg_len = np.sqrt((ab**2).sum(1))
        out = np.empty(len(pts))
        step = max(1, chunk // max(1, len(a)))
        for i in range(0, len(pts), step):
            p = pts[i : i + step, None, :]  # (n, 1, 2)
            lam = np.clip(((p - a) * ab).sum(-1) / ab2, 0.0, 1.0)  # (n, M)
            close = a + lam[..., None] * ab  # (n, M, 2)
            d2 = ((p - close) ** 2).sum(-1)
            best = np.argmin(d2, axis=1)  # (n,)
            out[i : i + step] = self.s_m[best] + lam[np.arange(len(best)), best] * seg_len[best]
        return out
