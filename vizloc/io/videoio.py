"""Writing videos: generated drives, test clips, benchmark inputs.

Codecs and the writer behind each:

=========  =============================  ==================  ===========================
codec      encoder                        containers          notes
=========  =============================  ==================  ===========================
``h264``   PyAV, libx264, yuv420p         .mp4 .mkv .mov      plays in browsers; even W, H
``vp9``    PyAV, libvpx-vp9, yuv420p      .webm .mkv .mp4     plays in browsers; even W, H
``vp8``    PyAV, libvpx, yuv420p          .webm .mkv          plays in browsers; even W, H
``mp4v``   cv2.VideoWriter (MPEG-4 pt 2)  .mp4 .avi .mov .mkv
``mjpg``   cv2.VideoWriter (Motion JPEG)  .avi .mkv .mov
=========  =============================  ==================  ===========================

Frames are ``(H, W, 3)`` uint8 BGR, all of one size. The file is written under a temporary
name in the destination folder (``.NAME.partial.EXT``) and renamed at the end, so an error
never leaves a half-written video behind (:func:`stream_mp4` writes H.264 into a fragmented
MP4 as chunks of bytes instead, for a streamed download). The PyAV codecs put a key frame every
``KEYFRAME_INTERVAL_S`` (2 s), so a random-access read decodes at most 2 s of video.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from vizloc.errors import ConfigError, InputError

CODECS = ("h264", "vp9", "vp8", "mp4v", "mjpg")
_CONTAINERS = {
    "h264": (".mp4", ".mkv", ".mov"),
    "vp9": (".webm", ".mkv", ".mp4"),
    "vp8": (".webm", ".mkv"),
    "mp4v": (".mp4", ".avi", ".mov", ".mkv"),
    "mjpg": (".avi", ".mkv", ".mov"),
}
_PYAV = {
    "h264": ("libx264", {"crf": "20", "preset": "veryfast"}),
    "vp9": (
        "libvpx-vp9",
        {"crf": "32", "b": "0", "deadline": "realtime", "cpu-used": "8", "row-mt": "1"},
    ),
    "vp8": ("libvpx", {"crf": "10", "b": "4M", "deadline": "realtime", "cpu-used": "8"}),
}
_FOURCC = {"mp4v": "mp4v", "mjpg": "MJPG"}
KEYFRAME_INTERVAL_S = 2.0  # PyAV codecs: a key frame every 2 s keeps seeking (scrubbing) cheap

__all__ = ["CODECS", "encode_image_folder", "stream_mp4", "write_video"]


def _check_frame(frame: np.ndarray, index: int, shape: tuple[int, ...] | None) -> None:
    if (
        not isinstance(frame, np.ndarray)
        or frame.dtype != np.uint8
        or frame.ndim != 3
        or frame.shape[2] != 3
    ):
        desc = (
            f"{frame.dtype} {frame.shape}"
            if isinstance(frame, np.ndarray)
            else type(frame).__name__
        )
        raise ConfigError("frames", f"frame {index} must be (H, W, 3) uint8 BGR, got {desc}")
    if shape is not None and frame.shape != shape:
        raise ConfigError("frames", f"frame {index} has shape {frame.shape}, frame 0 had {shape}")


def write_video(
    path: str | Path,
    frames: Iterable[np.ndarray],
    fps: float,
    codec: str = "h264",
    *,
    crf: int | None = None,
    preset: str | None = None,
) -> int:
    """Encode ``frames`` (each ``(H, W, 3)`` uint8 BGR) to ``path``; returns the count written.

    ``crf`` overrides the default constant-rate factor of the PyAV codecs (lower = better);
    ``preset`` the libx264 speed preset (default ``"veryfast"``; ``"superfast"`` encodes
    ~1.5x faster with ~40 % larger files).
    Raises :class:`ConfigError` for a bad codec/container/fps/frame and leaves no file behind.
    """
    p = Path(path)
    if codec not in CODECS:
        raise ConfigError("codec", f"unknown codec {codec!r}: expected one of {', '.join(CODECS)}")
    ext = p.suffix.lower()
    if ext not in _CONTAINERS[codec]:
        raise ConfigError(
            "codec",
            f"{codec} cannot go in a {ext or 'suffix-less'} file: use {', '.join(_CONTAINERS[codec])}",
        )
    if not (fps > 0 and np.isfinite(fps)):
        raise ConfigError("fps", f"must be a positive frame rate, got {fps}")
    if not p.parent.is_dir():
        raise InputError(p, "destination folder does not exist")
    tmp = p.with_name(f".{p.stem}.partial{p.suffix}")
    try:
        if codec in _PYAV:
            n = _write_pyav(tmp, iter(frames), fps, codec, crf, preset)
        else:
            n = _write_cv2(tmp, iter(frames), fps, codec)
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return n


def _first(frames: Iterator[np.ndarray]) -> np.ndarray:
    try:
        first = next(frames)
    except StopIteration:
        raise ConfigError("frames", "no frames to write") from None
    _check_frame(first, 0, None)
    return first


def _write_pyav(
    tmp: Path,
    frames: Iterator[np.ndarray],
    fps: float,
    codec: str,
    crf: int | None,
    preset: str | None,
) -> int:
    counts = _encode_pyav(str(tmp), _muxer(tmp), frames, fps, codec, crf, preset, {})
    return max(counts, default=0)


def _encode_pyav(
    target: str | _Sink,
    muxer: str,
    frames: Iterator[np.ndarray],
    fps: float,
    codec: str,
    crf: int | None,
    preset: str | None,
    container_options: dict[str, str],
    codec_options: dict[str, str] | None = None,
) -> Iterator[int]:
    """Encode ``frames`` into ``target`` (a path or a :class:`_Sink`); yields the number of
    frames encoded after each one (the muxer has written what it could by then)."""
    first = _first(frames)
    h, w = first.shape[:2]
    if h % 2 or w % 2:
        raise ConfigError("frames", f"{codec} (yuv420p) needs even width and height, got {w}x{h}")
    name, opts = _PYAV[codec]
    opts = {**opts, **(codec_options or {})}
    if crf is not None:
        opts["crf"] = str(int(crf))
    if preset is not None:
        if codec != "h264":
            raise ConfigError("preset", f"presets apply to h264 only, not {codec}")
        opts["preset"] = preset
    rate = Fraction(fps).limit_denominator(1001)
    n = 0
    with av.open(target, "w", format=muxer, options=container_options) as out:
        stream = out.add_stream(name, rate=rate, options=opts)
        assert isinstance(stream, av.VideoStream)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.codec_context.gop_size = max(1, round(KEYFRAME_INTERVAL_S * fps))
        frame: np.ndarray | None = first
        while frame is not None:
            _check_frame(frame, n, first.shape)
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="bgr24")
            vf.pts = n
            vf.time_base = 1 / rate
            out.mux(stream.encode(vf))
            n += 1
            yield n
            frame = next(frames, None)
        out.mux(stream.encode(None))
    yield n


class _Sink:
    """A write-only file for PyAV's muxer that keeps what was written until it is taken."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def write(self, data: bytes) -> int:
        self._parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        """Nothing to flush: the parts wait for :meth:`take`."""

    def take(self) -> bytes:
        out = b"".join(self._parts)
        self._parts.clear()
        return out


# fragmented MP4: a header with no sample table, then one fragment per key frame, so it is
# written front to back and plays (and probes) without seeking
_FRAGMENTED = {"movflags": "frag_keyframe+empty_moov+default_base_moof"}
# no B-frames: a fragmented MP4 has no edit list to hide their decoding delay, so with them
# the first frame would show at 2 frame periods instead of 0 (a player seeking to frame i
# by time would be 2 frames off)
_NO_B_FRAMES = {"bf": "0"}


def stream_mp4(
    frames: Iterable[np.ndarray], fps: float, *, crf: int | None = None, preset: str | None = None
) -> Iterator[bytes]:
    """H.264 in a fragmented MP4, as byte chunks while ``frames`` are encoded.

    Each chunk is what the muxer wrote since the last one (empty ones are left out): the
    header first, then a fragment about every ``KEYFRAME_INTERVAL_S``, so the memory held is
    a couple of fragments whatever the length. Frame ``i`` is shown at ``i / fps`` (no
    B-frames, whose delay would shift it). Closing the iterator stops the encoder (and
    closes ``frames`` if it is a generator). Browsers and PyAV play the result as it is.
    """
    if not (fps > 0 and np.isfinite(fps)):
        raise ConfigError("fps", f"must be a positive frame rate, got {fps}")
    sink = _Sink()
    source = iter(frames)
    try:
        encoder = _encode_pyav(
            sink, "mp4", source, fps, "h264", crf, preset, dict(_FRAGMENTED), _NO_B_FRAMES
        )
        for _ in encoder:
            chunk = sink.take()
            if chunk:
                yield chunk
        chunk = sink.take()
        if chunk:
            yield chunk
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()


def _muxer(p: Path) -> str:
    return {".mp4": "mp4", ".mkv": "matroska", ".mov": "mov", ".webm": "webm", ".avi": "avi"}[
        p.suffix.lower()
    ]


def _write_cv2(tmp: Path, frames: Iterator[np.ndarray], fps: float, codec: str) -> int:
    first = _first(frames)
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*_FOURCC[codec]), float(fps), (w, h))
    if not writer.isOpened():
        raise ConfigError("codec", f"OpenCV cannot write {codec} to {tmp.suffix} files here")
    n = 0
    try:
        frame: np.ndarray | None = first
        while frame is not None:
            _check_frame(frame, n, first.shape)
            writer.write(frame)
            n += 1
            frame = next(frames, None)
    finally:
        writer.release()
    return n


def encode_image_folder(
    folder: str | Path, out_path: str | Path, fps: float, codec: str = "h264"
) -> int:
    """Encode every image of ``folder`` (natural sort order) into one video; returns the count.

    Images are read one at a time (the folder is never held in memory); an unreadable image
    or one whose size differs from the first raises :class:`InputError` naming it.
    """
    from vizloc.io.sources import open_source  # sources imports nothing from here at import time

    with open_source(folder, fps=fps) as src:
        return write_video(out_path, (f.image for f in src.frames()), fps, codec)
