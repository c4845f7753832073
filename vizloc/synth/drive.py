"""The generated demo drive: two traversals of one procedural street, geo-referenced.

``generate_drive(out_dir, SynthConfig(seed=...))`` renders (with :mod:`vizloc.synth.street`)

* a **map drive**: near-constant speed (±6 %) in the outer lane, neutral daylight;
* a **query drive** over the same route: a different, strongly varying speed
  ``v(t) = v_q (1 + a sin(2π t / T1 + φ1) + a/2 sin(2π t / T2 + φ2))`` (floored at 0.25 v_q),
  a lateral offset (default 1.5 m, with a ±0.3 m drift), a higher camera, and other light:
  evening sky, left façades and a building shadow band on the road darkened, then the
  per-channel tone curve ``out = 255 · gain · cast_c · (in / 255)^gamma``.

The query starts where the map starts and ends where it ends, so its ground truth covers the
map route. With ``query_jump_at_s`` it is cut there and goes on ``query_jump_m`` further along
the route (a kidnapped vehicle: the filter has to find itself again). Positions are local ENU metres (x east, y north, the route starts at the origin,
yaw counter-clockwise from +x), converted to WGS84 with :func:`vizloc.io.geo.enu_to_wgs84` about
``origin_lat_deg, origin_lon_deg``.

Files written to ``out_dir`` (each atomically: temporary name, then rename; the manifest last,
so its presence means the set is complete):

=====================  =================================================================
``map.mp4``            H.264 map drive, ``fps``, ``width_px x height_px``
``query.mp4``          H.264 query drive
``map_track.csv``      ``t_s,lat,lon,yaw_rad`` per map frame
``map_track.gpx``      the same as GPX 1.1 (times from ``start_utc``)
``query_track.csv``    ``t_s,lat,lon`` per query frame: the query's ground truth
``manifest.json``      seed, fps, size, frame counts, lengths in metres, lateral offset, light
=====================  =================================================================

Rendering runs at ``render_scale`` × the output size and is upscaled (bilinear): 0.5 keeps the
default drive (about 72 s of map video) within ~30 s on two cores; 1.0 renders every pixel.
Deterministic: the same config (seed included) gives identical track files and frames.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

from vizloc.errors import ConfigError, InputError
from vizloc.io.geo import enu_to_wgs84
from vizloc.io.trackio import write_track_csv, write_track_gpx
from vizloc.io.videoio import write_video
from vizloc.synth.street import Camera, Street, StreetRenderer, StreetShape, build_street

__all__ = ["Drive", "QueryLight", "SynthConfig", "generate_drive", "plan_drives"]


@dataclass(frozen=True)
class QueryLight:
    """The query drive's light change (the map drive is neutral daylight)."""

    gain: float = 0.72
    gamma: float = 1.3
    cast_bgr: tuple[float, float, float] = (0.85, 0.97, 1.15)
    shadow_strength: float = 0.45  # fraction by which shaded façades / road are darkened


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of the generated drive (defaults: ~72 s of 640x480 map video at 12 fps)."""

    seed: int = 0
    duration_s: float = 72.0  # length of the map video
    fps: float = 12.0
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 70.0
    render_scale: float = 0.5
    map_speed_mps: float = 7.0
    query_speed_mps: float = 6.0
    query_speed_swing: float = 0.45  # relative amplitude of the query's speed changes
    map_lateral_m: float = -4.5  # signed offset from the centreline, + = left
    lateral_offset_m: float = 1.5  # query minus map
    # a kidnap: at this query time [s] the query jumps ahead along the route (None: no jump)
    query_jump_at_s: float | None = None
    query_jump_m: float = 0.0  # how far ahead [m]
    map_camera_height_m: float = 1.4
    query_camera_height_m: float = 1.55
    origin_lat_deg: float = 47.3769
    origin_lon_deg: float = 8.5417
    start_utc: str = "2026-06-01T10:00:00+00:00"
    street: StreetShape = field(default_factory=StreetShape)
    light: QueryLight = field(default_factory=QueryLight)

    def __post_init__(self) -> None:
        checks = {
            "duration_s": self.duration_s > 0,
            "fps": 0 < self.fps <= 120,
            "width_px": 16 <= self.width_px <= 4096 and self.width_px % 2 == 0,
            "height_px": 16 <= self.height_px <= 4096 and self.height_px % 2 == 0,
            "hfov_deg": 10 <= self.hfov_deg <= 150,
            "render_scale": 0.1 <= self.render_scale <= 1.0,
            "map_speed_mps": 0.5 <= self.map_speed_mps <= 40,
            "query_speed_mps": 0.5 <= self.query_speed_mps <= 40,
            "query_speed_swing": 0 <= self.query_speed_swing < 1,
            "map_lateral_m": abs(self.map_lateral_m) < self.street.road_half_width_m,
            "lateral_offset_m": abs(self.map_lateral_m + self.lateral_offset_m)
            < self.street.road_half_width_m,
            "query_jump_m": self.query_jump_m >= 0,
            "query_jump_at_s": self.query_jump_at_s is None or self.query_jump_at_s > 0,
            "map_camera_height_m": 0.3 <= self.map_camera_height_m <= 5,
            "query_camera_height_m": 0.3 <= self.query_camera_height_m <= 5,
            "origin_lat_deg": abs(self.origin_lat_deg) <= 85,
            "origin_lon_deg": abs(self.origin_lon_deg) <= 180,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(name, f"value {getattr(self, name)!r} is out of range")
        try:
            datetime.fromisoformat(self.start_utc)
        except ValueError:
            raise ConfigError("start_utc", f"{self.start_utc!r} is not ISO 8601") from None


@dataclass(frozen=True)
class Drive:
    """One traversal: per frame ``t_s, s_m, lateral_m, xy_m (F, 2), yaw_rad``, camera height."""

    t_s: np.ndarray
    s_m: np.ndarray
    lateral_m: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    camera_height_m: float

    @property
    def frames(self) -> int:
        return len(self.t_s)


def _drive(street: Street, t: np.ndarray, s: np.ndarray, d: np.ndarray, height_m: float) -> Drive:
    xy, road_heading = street.pose_at(s, d)
    dd_ds = np.gradient(d, s) if len(s) > 1 else np.zeros_like(s)
    return Drive(t, s, d, xy, road_heading + np.arctan(dd_ds), height_m)


def plan_drives(
    cfg: SynthConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc length and lateral offset per frame: ``(t_map, s_map, d_map, t_q, s_q, d_q)``."""
    dt = 1.0 / cfg.fps
    n = max(2, round(cfg.duration_s * cfg.fps))
    t_map = np.arange(n) * dt
    v_map = cfg.map_speed_mps * (
        1 + 0.06 * np.sin(2 * math.pi * t_map / 23.0 + rng.uniform(0, 2 * math.pi))
    )
    s_map = np.concatenate([[0.0], np.cumsum(v_map[:-1]) * dt])
    length = float(s_map[-1])
    d_map = cfg.map_lateral_m + 0.15 * np.sin(
        2 * math.pi * s_map / 70.0 + rng.uniform(0, 2 * math.pi)
    )
    # query: integrate a varying speed until the end of the map route
    periods = rng.uniform([14.0, 5.0], [22.0, 9.0])
    phases = rng.uniform(0, 2 * math.pi, 2)
    a = cfg.query_speed_swing
    n_max = int(length / (0.25 * cfg.query_speed_mps) * cfg.fps) + 2
    t_q = np.arange(n_max) * dt
    v_q = cfg.query_speed_mps * (
        1
        + a * np.sin(2 * math.pi * t_q / periods[0] + phases[0])
        + 0.5 * a * np.sin(2 * math.pi * t_q / periods[1] + phases[1])
    )
    v_q = np.maximum(v_q, 0.25 * cfg.query_speed_mps)
    s_q = np.concatenate([[0.0], np.cumsum(v_q[:-1]) * dt])
    if cfg.query_jump_at_s is not None:  # the kidnap: every frame from then on further ahead
        s_q = s_q + np.where(t_q >= cfg.query_jump_at_s, cfg.query_jump_m, 0.0)
    n_q = int(np.searchsorted(s_q, length)) + 1
    t_q, s_q = t_q[:n_q], np.minimum(s_q[:n_q], length)
    d_q = (
        d_map[0]
        + cfg.lateral_offset_m
        + 0.3 * np.sin(2 * math.pi * s_q / 55.0 + rng.uniform(0, 2 * math.pi))
    )
    return t_map, s_map, d_map, t_q, s_q, d_q


def _tone_lut(light: QueryLight) -> np.ndarray:
    """``(1, 256, 3)`` uint8 lookup table of the query's tone curve, per BGR channel."""
    x = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([255.0 * light.gain * c * x**light.gamma for c in light.cast_bgr], axis=-1)
    return np.clip(np.round(lut), 0, 255).astype(np.uint8)[None]


def _frames(
    renderer: StreetRenderer,
    drive: Drive,
    variant: int,
    size: tuple[int, int],
    lut: np.ndarray | None,
) -> Iterator[np.ndarray]:
    for k in range(drive.frames):
        img = renderer.render(
            float(drive.xy_m[k, 0]),
            float(drive.xy_m[k, 1]),
            float(drive.yaw_rad[k]),
            float(drive.s_m[k]),
            drive.camera_height_m,
            variant,
        )
        if img.shape[1::-1] != size:
            img = cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)
        yield cv2.LUT(img, lut) if lut is not None else img


def _lat_lon(cfg: SynthConfig, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lat, lon, _ = enu_to_wgs84(xy[:, 0], xy[:, 1], 0.0, cfg.origin_lat_deg, cfg.origin_lon_deg)
    return lat, lon


def generate_drive(out_dir: str | Path, cfg: SynthConfig | None = None) -> dict[str, object]:
    """Render and write the demo drive into ``out_dir`` (created); returns the manifest."""
    cfg = cfg or SynthConfig()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output path exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").unlink(missing_ok=True)  # present again only once all files are new
    rng = np.random.default_rng(cfg.seed)
    t_map, s_map, d_map, t_q, s_q, d_q = plan_drives(cfg, rng)
    street = build_street(rng, float(s_map[-1]), cfg.street, cfg.light.shadow_strength)
    map_drive = _drive(street, t_map, s_map, d_map, cfg.map_camera_height_m)
    query_drive = _drive(street, t_q, s_q, d_q, cfg.query_camera_height_m)
    rw = max(16, 2 * round(cfg.width_px * cfg.render_scale / 2))
    rh = max(16, 2 * round(cfg.height_px * cfg.render_scale / 2))
    renderer = StreetRenderer(street, Camera(rw, rh, math.radians(cfg.hfov_deg)))
    size = (cfg.width_px, cfg.height_px)
    jobs = [
        (out / "map.mp4", _frames(renderer, map_drive, 0, size, None)),
        (out / "query.mp4", _frames(renderer, query_drive, 1, size, _tone_lut(cfg.light))),
    ]
    # the two videos render and encode in parallel (numpy, OpenCV and x264 release the GIL)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [
            pool.submit(write_video, p, f, cfg.fps, "h264", crf=23, preset="superfast")
            for p, f in jobs
        ]
        for fut in futures:
            fut.result()
    lat, lon = _lat_lon(cfg, map_drive.xy_m)
    write_track_csv(
        out / "map_track.csv", {"t_s": t_map, "lat": lat, "lon": lon, "yaw_rad": map_drive.yaw_rad}
    )
    write_track_gpx(
        out / "map_track.gpx",
        np.stack([lat, lon], 1),
        t_map,
        datetime.fromisoformat(cfg.start_utc),
        "vizloc synth map drive",
    )
    q_lat, q_lon = _lat_lon(cfg, query_drive.xy_m)
    write_track_csv(out / "query_track.csv", {"t_s": t_q, "lat": q_lat, "lon": q_lon})
    v_q = np.diff(s_q) * cfg.fps
    manifest: dict[str, object] = {
        "generator": "vizloc.synth.drive",
        "format_version": 1,
        "seed": cfg.seed,
        "fps": cfg.fps,
        "width_px": cfg.width_px,
        "height_px": cfg.height_px,
        "origin_lat_lon_deg": [cfg.origin_lat_deg, cfg.origin_lon_deg],
        "route_length_m": round(float(s_map[-1]), 3),
        "map": {
            "video": "map.mp4",
            "track_csv": "map_track.csv",
            "track_gpx": "map_track.gpx",
            "frames": map_drive.frames,
            "duration_s": round(map_drive.frames / cfg.fps, 3),
            "length_m": round(float(s_map[-1]), 3),
            "mean_speed_mps": round(float(s_map[-1] / t_map[-1]), 3),
            "lateral_m": cfg.map_lateral_m,
            "camera_height_m": cfg.map_camera_height_m,
            "light": "daylight",
        },
        "query": {
            "video": "query.mp4",
            "track_csv": "query_track.csv",
            "frames": query_drive.frames,
            "duration_s": round(query_drive.frames / cfg.fps, 3),
            "length_m": round(float(s_q[-1]), 3),
            "speed_mps_min": round(float(v_q.min()), 3),
            "speed_mps_max": round(float(v_q.max()), 3),
            "lateral_offset_m": cfg.lateral_offset_m,
            "jump": None
            if cfg.query_jump_at_s is None
            else {"at_s": cfg.query_jump_at_s, "ahead_m": cfg.query_jump_m},
            "camera_height_m": cfg.query_camera_height_m,
            "light": {"name": "evening, left side in shade", **asdict(cfg.light)},
        },
        "config": asdict(cfg),
    }
    tmp = out / ".manifest.json.partial"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, out / "manifest.json")
    return manifest
