"""The key-frame map: geo-referenced map images along a reference drive, and its builder.

Map building follows the thesis's offline stage (Schlachtman 2010, §3.1): every frame of the
reference drive is converted to grey scale, edge-detected and described; key frames are kept
every ``keyframe_spacing_m`` of arc length along the drive (or every ``keyframe_every`` frames),
and frames with almost no texture (tunnels, black frames) are skipped and counted.

A map folder holds::

    map.json          metadata: source, track, parameters, counts, descriptor shapes, version
    keyframes.npz     per key frame (M,): frame_index, t_s, s_m (arc length along the drive),
                      xy_m (M, 2) local metres (x east, y north), yaw_rad, lat_lon_deg (M, 2)
                      (NaN without a geographic track), texture (its texture_score; absent
                      from maps built before it was kept)
    frames.npz        per source frame seen (F,): frame_index, t_s, s_m, xy_m — maps a source
                      frame index to its place (used for --truth index)
    desc_<scorer>.npy (M, h, w) float32 descriptors for each scorer (memory-mapped on load)
    thumbs/NNNNNN.jpg a JPEG thumbnail of each key frame, NNNNNN the key-frame number

The folder is built under a temporary sibling name and renamed when complete, so an error or
Ctrl-C never leaves a half-written map behind.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.errors import ConfigError, InputError, VizlocError
from vizloc.io.geo import Track, spaced_track, track_positions_at
from vizloc.io.sources import open_source
from vizloc.io.trackio import read_track
from vizloc.route.preprocess import TEXTURE_MIN, texture_score
from vizloc.route.scorers import Scorer
from vizloc.route.scoring import SCORER_NAMES, make_scorer
from vizloc.run.store import write_json_atomic

MAP_VERSION = 1


ASSUMED_SPACING_M = 1.0  # [m] frame spacing of a drive with no track and no spacing_m given


@dataclass(frozen=True)
class MapBuildConfig:
    """Parameters of the map builder.

    keyframe_spacing_m: keep a key frame every this many metres of arc length (ignored when
        ``keyframe_every`` is set).
    keyframe_every: keep every k-th usable frame instead of spacing by distance.
    spacing_m: without a track, frames are taken as equally spaced this far apart along a line.
    min_texture: frames whose :func:`vizloc.route.preprocess.texture_score` (mean gradient, grey
        levels per pixel) is below are skipped; the default skips tunnels and black frames.
    scorers: descriptors stored for these scorers.
    thumb_width_px: width of the JPEG thumbnails.
    fps: frame rate for image folders (video files carry their own).
    start, stop, stride: which source frames to read.
    """

    keyframe_spacing_m: float = 1.0
    keyframe_every: int | None = None
    spacing_m: float | None = None
    min_texture: float = TEXTURE_MIN
    scorers: tuple[str, ...] = SCORER_NAMES
    thumb_width_px: int = 160
    fps: float | None = None
    start: int = 0
    stop: int | None = None
    stride: int = 1

    def validate(self) -> None:
        if not self.keyframe_spacing_m > 0:
            raise ConfigError("keyframe_spacing_m", "must be > 0")
        if self.keyframe_every is not None and self.keyframe_every < 1:
            raise ConfigError("keyframe_every", "must be >= 1")
        if self.spacing_m is not None and not self.spacing_m > 0:
            raise ConfigError("spacing_m", "must be > 0")
        if self.stride < 1:
            raise ConfigError("stride", "must be >= 1")
        if self.start < 0:
            raise ConfigError("start", "must be >= 0")
        if self.stop is not None and self.stop <= self.start:
            raise ConfigError("stop", "must be greater than start")
        if not 8 <= self.thumb_width_px <= 1024:
            raise ConfigError("thumb_width_px", "must be in [8, 1024]")
        for name in self.scorers:
            if name not in SCORER_NAMES:
                raise ConfigError("scorers", f"unknown scorer {name!r}; known: {SCORER_NAMES}")
        if not self.scorers:
            raise ConfigError("scorers", "at least one scorer is needed")


@dataclass(frozen=True)
class BuildProgress:
    """What the builder reports while it runs."""

    frames_read: int
    frames_total: int
    keyframes: int
    skipped_texture: int
    keyframe_index: int | None = None  # the key frame just added, if any
    # Of that key frame: its source frame, arc length, position and JPEG thumbnail.
    keyframe_frame: int | None = None
    keyframe_s_m: float | None = None
    keyframe_xy_m: tuple[float, float] | None = None
    keyframe_jpeg: bytes | None = None


@dataclass
class KeyframeMap:
    """A loaded map. Arrays are ``(M, ...)`` over key frames unless named ``frames_*``."""

    path: Path
    meta: dict[str, Any]
    frame_index: np.ndarray
    t_s: np.ndarray
    s_m: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    lat_lon_deg: np.ndarray
    frames_index: np.ndarray
    frames_t_s: np.ndarray
    frames_s_m: np.ndarray
    frames_xy_m: np.ndarray
    texture: np.ndarray | None = None  # (M,) texture_score of each key frame, if the map has it
    _descriptors: dict[str, np.ndarray] = field(default_factory=dict)
    # (yaw_rad, cos, sin) of the last heading_at: a step asks for one heading per frame
    _yaw_cos_sin: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )

    @property
    def size(self) -> int:
        """Number of key frames M."""
        return int(self.s_m.shape[0])

    @property
    def length_m(self) -> float:
        """Arc length of the mapped route from the first to the last key frame."""
        return float(self.s_m[-1] - self.s_m[0]) if self.size else 0.0

    @property
    def nominal_speed_mps(self) -> float:
        """Median speed of the reference drive (m/s) between consecutive source frames."""
        return float(self.meta["nominal_speed_mps"])

    @property
    def frame_aspect(self) -> float | None:
        """Width over height of the reference drive's frames (None: the map does not say)."""
        meta = self.meta.get("source_meta") or {}
        width, height = meta.get("width"), meta.get("height")
        if not isinstance(width, int) or not isinstance(height, int) or min(width, height) < 1:
            return None
        return width / height

    @property
    def keyframe_spacing_m(self) -> float:
        """Median arc-length gap between consecutive key frames."""
        if self.size < 2:
            return 1.0
        return float(np.median(np.diff(self.s_m)))

    def descriptors(self, scorer: str) -> np.ndarray:
        """``(M, h, w)`` float32 descriptors for ``scorer`` (memory-mapped)."""
        if scorer not in self._descriptors:
            path = self.path / f"desc_{scorer}.npy"
            if not path.is_file():
                have = self.meta.get("scorers", [])
                raise ConfigError(
                    "scorer", f"map {self.path} has no {scorer!r} descriptors ({have})"
                )
            self._descriptors[scorer] = np.load(path, mmap_mode="r")
        return self._descriptors[scorer]

    def point_at(self, s_m: np.ndarray) -> np.ndarray:
        """``(N, 2)`` positions at arc lengths ``s_m`` ``(N,)`` along the route (clamped)."""
        s = np.asarray(s_m, dtype=np.float64)
        return np.stack(
            [np.interp(s, self.s_m, self.xy_m[:, 0]), np.interp(s, self.s_m, self.xy_m[:, 1])],
            axis=-1,
        )

    def heading_at(self, s_m: np.ndarray) -> np.ndarray:
        """``(N,)`` route heading (yaw, rad) at arc lengths ``s_m``."""
        s = np.asarray(s_m, dtype=np.float64)
        cached = self._yaw_cos_sin
        if cached is None or cached[0] is not self.yaw_rad:
            cached = (self.yaw_rad, np.cos(self.yaw_rad), np.sin(self.yaw_rad))
            self._yaw_cos_sin = cached
        c = np.interp(s, self.s_m, cached[1])
        n = np.interp(s, self.s_m, cached[2])
        return np.arctan2(n, c)

    def frame_at(self, s_m: np.ndarray) -> np.ndarray:
        """Source-frame index (fractional) of the reference drive at arc lengths ``s_m``."""
        return np.interp(np.asarray(s_m, dtype=np.float64), self.frames_s_m, self.frames_index)

    def s_of_frame(self, frame_index: np.ndarray) -> np.ndarray:
        """Arc length of reference-drive source frames (fractional indices interpolate)."""
        fi = np.asarray(frame_index, dtype=np.float64)
        return np.interp(fi, self.frames_index, self.frames_s_m)

    def project(self, xy_m: np.ndarray) -> np.ndarray:
        """``(N,)`` arc length of the closest point of the route to each ``(N, 2)`` position."""
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        a = self.xy_m[:-1]
        b = self.xy_m[1:]
        if len(a) == 0:
            return np.full(len(p), float(self.s_m[0]) if self.size else 0.0)
        ab = b - a
        den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        out = np.empty(len(p))
        for start in range(0, len(p), 256):  # chunk: (256, M) temporaries
            q = p[start : start + 256, None, :]
            t = np.clip(np.einsum("nmj,mj->nm", q - a[None], ab) / den[None], 0.0, 1.0)
            closest = a[None] + t[..., None] * ab[None]
            d2 = np.sum((q - closest) ** 2, axis=-1)
            j = np.argmin(d2, axis=1)
            seg_len = self.s_m[1:] - self.s_m[:-1]
            out[start : start + 256] = self.s_m[j] + t[np.arange(len(j)), j] * seg_len[j]
        return out

    def thumbnail_path(self, k: int) -> Path:
        """JPEG thumbnail of key frame ``k``."""
        return self.path / "thumbs" / f"{k:06d}.jpg"


def load_map(path: str | Path) -> KeyframeMap:
    """Load a map folder written by :func:`build_map`."""
    path = Path(path)
    meta_path = path / "map.json"
    if not meta_path.is_file():
        raise InputError(path, "not a vizloc map (map.json is missing)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        kf = np.load(path / "keyframes.npz")
        fr = np.load(path / "frames.npz")
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(path, f"corrupt map: {exc}") from exc
    if meta.get("version") != MAP_VERSION:
        raise InputError(meta_path, f"map version {meta.get('version')} is not {MAP_VERSION}")
    return KeyframeMap(
        path=path,
        meta=meta,
        frame_index=kf["frame_index"],
        t_s=kf["t_s"],
        s_m=kf["s_m"],
        xy_m=kf["xy_m"],
        yaw_rad=kf["yaw_rad"],
        lat_lon_deg=kf["lat_lon_deg"],
        frames_index=fr["frame_index"],
        frames_t_s=fr["t_s"],
        frames_s_m=fr["s_m"],
        frames_xy_m=fr["xy_m"],
        texture=kf["texture"] if "texture" in kf.files else None,
    )


def _thumbnail(image: np.ndarray, width_px: int) -> bytes:
    h, w = image.shape[:2]
    height = max(1, round(h * width_px / w))
    small = cv2.resize(image, (width_px, height), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise VizlocError("JPEG encoding of a thumbnail failed")
    return bytes(buf)


def _headings(xy: np.ndarray) -> np.ndarray:
    """Yaw of the direction of travel at each position (central differences)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def build_map(
    source: str | Path,
    out_dir: str | Path,
    cfg: MapBuildConfig = MapBuildConfig(),
    track: str | Path | Track | None = None,
    progress: Callable[[BuildProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> KeyframeMap:
    """Build a key-frame map from a reference drive and write it to ``out_dir`` atomically.

    Parameters
    ----------
    source: video file or image folder of the reference drive.
    out_dir: the map folder to create (must not exist).
    track: the drive's geo-reference (CSV/GPX path or a loaded :class:`Track`); without one,
        frames are equally spaced ``cfg.spacing_m`` apart (default 1 m).
    progress: called after every frame read.
    should_stop: polled per frame; returning True aborts the build (nothing is left behind).
    """
    cfg.validate()
    out = Path(out_dir)
    if out.exists():
        raise VizlocError(f"{out}: map folder already exists")
    if track is not None and cfg.spacing_m is not None:
        raise ConfigError("spacing_m", "give a track or a frame spacing, not both")
    trk = read_track(track) if isinstance(track, str | Path) else track
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.building-{int(time.time() * 1000)}")
    tmp.mkdir()
    try:
        result = _build_into(Path(source), tmp, cfg, trk, progress, should_stop)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    result.path = out
    return result


def _build_into(
    source: Path,
    tmp: Path,
    cfg: MapBuildConfig,
    trk: Track | None,
    progress: Callable[[BuildProgress], None] | None,
    should_stop: Callable[[], bool] | None,
) -> KeyframeMap:
    scorers: list[Scorer] = [make_scorer(name) for name in cfg.scorers]
    (tmp / "thumbs").mkdir()
    started = time.perf_counter()
    with open_source(source, fps=cfg.fps) as src:
        meta_src = src.meta
        stop = meta_src.frames if cfg.stop is None else min(cfg.stop, meta_src.frames)
        if cfg.start >= stop:
            raise ConfigError(
                "start", f"start {cfg.start} is past the source's {meta_src.frames} frames"
            )
        total = len(range(cfg.start, stop, cfg.stride))
        if trk is None:
            trk = spaced_track(meta_src.frames, cfg.spacing_m or ASSUMED_SPACING_M)
        frames_index: list[int] = []
        frames_t: list[float] = []
        frames_xy: list[np.ndarray] = []
        kf_rows: list[int] = []  # positions in the frames_* lists
        kf_texture: list[float] = []
        descs: dict[str, list[np.ndarray]] = {s.name: [] for s in scorers}
        skipped = 0
        s_acc = 0.0
        s_list: list[float] = []
        last_kf_s: float | None = None
        usable = 0
        for n_read, frame in enumerate(
            src.frames(start=cfg.start, stop=stop, stride=cfg.stride), 1
        ):
            if should_stop is not None and should_stop():
                raise KeyboardInterrupt("map build cancelled")
            xy = track_positions_at(trk, np.array([frame.index]), np.array([frame.t_s]))[0]
            if frames_xy:
                s_acc += float(np.hypot(*(xy - frames_xy[-1])))
            frames_index.append(frame.index)
            frames_t.append(frame.t_s)
            frames_xy.append(np.asarray(xy, dtype=np.float64))
            s_list.append(s_acc)
            gray = frame.gray_image()
            added: int | None = None
            thumb: bytes | None = None
            texture = texture_score(gray)
            if texture < cfg.min_texture:
                skipped += 1
            else:
                if cfg.keyframe_every is not None:
                    take = usable % cfg.keyframe_every == 0
                else:
                    take = last_kf_s is None or s_acc - last_kf_s >= cfg.keyframe_spacing_m - 1e-9
                usable += 1
                if take:
                    last_kf_s = s_acc
                    added = len(kf_rows)
                    kf_rows.append(len(frames_index) - 1)
                    kf_texture.append(texture)
                    for sc in scorers:
                        descs[sc.name].append(sc.describe(gray))
                    thumb = _thumbnail(frame.image, cfg.thumb_width_px)
                    (tmp / "thumbs" / f"{added:06d}.jpg").write_bytes(thumb)
            if progress is not None:
                kf: dict[str, Any] = {}
                if added is not None:
                    x, y = frames_xy[-1]
                    kf = {
                        "keyframe_frame": int(frame.index),
                        "keyframe_s_m": float(s_acc),
                        "keyframe_xy_m": (float(x), float(y)),
                        "keyframe_jpeg": thumb,
                    }
                progress(BuildProgress(n_read, total, len(kf_rows), skipped, added, **kf))
    if len(kf_rows) < 2:
        raise InputError(source, f"only {len(kf_rows)} usable key frame(s): a map needs at least 2")
    f_index = np.asarray(frames_index, dtype=np.int64)
    f_t = np.asarray(frames_t, dtype=np.float64)
    f_xy = np.asarray(frames_xy, dtype=np.float64)
    f_s = np.asarray(s_list, dtype=np.float64)
    if not f_s[-1] > 0:
        raise InputError(source, "the track does not move: the route has zero length")
    rows = np.asarray(kf_rows)
    yaw_all = _headings(f_xy)
    if trk.lat_lon_deg is not None:
        from vizloc.io.geo import lat_lon_at

        lat_lon = np.asarray(lat_lon_at(trk, f_index[rows], f_t[rows]), dtype=np.float64)
    else:
        lat_lon = np.full((len(rows), 2), np.nan)
    dt = np.diff(f_t)
    ds = np.diff(f_s)
    moving = dt > 0
    speed = float(np.median(ds[moving] / dt[moving])) if moving.any() else 1.0
    if not speed > 0:
        speed = float(f_s[-1] / max(f_t[-1] - f_t[0], 1e-9))
    np.savez(
        tmp / "keyframes.npz",
        frame_index=f_index[rows],
        t_s=f_t[rows],
        s_m=f_s[rows],
        xy_m=f_xy[rows],
        yaw_rad=yaw_all[rows],
        lat_lon_deg=lat_lon,
        texture=np.asarray(kf_texture, dtype=np.float64),
    )
    np.savez(tmp / "frames.npz", frame_index=f_index, t_s=f_t, s_m=f_s, xy_m=f_xy)
    shapes = {}
    for name, items in descs.items():
        arr = np.stack(items).astype(np.float32)
        np.save(tmp / f"desc_{name}.npy", arr)
        shapes[name] = list(arr.shape[1:])
    meta = {
        "version": MAP_VERSION,
        "source": str(source),
        "source_meta": asdict(meta_src),
        "track": None if trk is None else {"has_lat_lon": trk.lat_lon_deg is not None},
        "config": asdict(cfg),
        "scorers": list(cfg.scorers),
        "descriptor_shapes": shapes,
        "frames_read": len(f_index),
        "skipped_texture": skipped,
        "keyframes": len(rows),
        "route_length_m": float(f_s[rows][-1] - f_s[rows][0]),
        "nominal_speed_mps": speed,
        "origin_lat_lon_deg": None
        if trk.origin_lat_lon_deg is None
        else list(trk.origin_lat_lon_deg),
        "build_seconds": time.perf_counter() - started,
    }
    write_json_atomic(tmp / "map.json", meta)
    return load_map(tmp)


def describe_frames(scorer: Scorer, images: Sequence[np.ndarray]) -> np.ndarray:
    """Stack ``scorer.describe`` over images: ``(F, h, w)`` float32."""
    return np.stack([scorer.describe(im) for im in images]).astype(np.float32)
