"""Frames with index and timestamp from a video file or an image folder, streamed.

``open_source(path)`` returns a :class:`FrameSource` (a context manager): ``meta`` describes
the source, ``frames(start, stop, stride)`` streams :class:`Frame` records and ``read(i)``
fetches one frame by index (seeking, for the dashboard's scrub bar). Nothing holds more than
the current frame (and the decoder's own buffers) in memory.

Videos (any codec FFmpeg decodes: H.264, HEVC, VP8/VP9, MPEG-4 part 2, MJPEG, …) are
demuxed and decoded with PyAV. Opening a video demuxes its packets once, without decoding —
cheap — which gives the exact frame count, the container's presentation timestamps
(``t_s = (pts - pts_0) · time_base``; frames lacking a pts get ``index / fps``) and the truncation
check: a file holding fewer frames than its header announces (by frame count, or by
duration × rate) is refused by :func:`probe`. A cut-off MP4 whose index (``moov`` atom) is
missing is recognised by its ``ftyp`` box and named as such. Data that demuxes but will not
decode is reported when iteration reaches it, with the frame number; ``probe(full=True)``
decodes everything up front.

Image folders: ``*.jpg|jpeg|png|bmp|tif|tiff`` (case-insensitive, hidden files and
sub-folders ignored) in natural sort order (``img2.png`` before ``img10.png``),
``t_s = index / fps`` with ``fps`` 1.0 unless given. All images must share the first one's
size. Images are decoded as 3-channel BGR (grey files are expanded). Each image's size is read
from its header (Pillow, no decoding) first, so an absurd size (say 20000×20000) is refused
before a gigabyte of pixels is allocated; videos are checked on their stream header.

Every frame also carries its grey image, what the descriptors are computed from: a video's
luma plane as the decoder gives it (limited-range luma stretched to 0–255: the grey image
FFmpeg's own conversion gives, without converting the colour), an image's BGR → grey.
``frames(color=False)`` skips the colour image altogether (``image`` is then the grey one):
a frame described and never shown costs about 30 % less to decode (2.6 → 1.85 ms of CPU for
a 640×480 H.264 frame, the fastest of 6 runs each, in turn).

Every problem raises :class:`vizloc.errors.InputError` naming the file (the image, for a bad
image in a folder) and what is wrong.
"""

from __future__ import annotations

import math
import re
import struct
import warnings
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import av
import av.error
import cv2
import numpy as np
import PIL.Image

from vizloc.errors import ConfigError, InputError
from vizloc.io.luma import luma

MIN_SIDE_PX = 8
MAX_SIDE_PX = 16384
MAX_PIXELS = 50_000_000  # one frame; 8K UHD (7680×4320) is 33 M
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
_IMAGE_CODEC = {
    ".jpg": "jpeg",
    ".jpeg": "jpeg",
    ".png": "png",
    ".bmp": "bmp",
    ".tif": "tiff",
    ".tiff": "tiff",
}
_SEEK_AHEAD_FRAMES = 48  # read(i) decodes forward instead of seeking when i is this close ahead

__all__ = ["Frame", "FrameSource", "SourceMeta", "natural_key", "open_source", "probe"]


@dataclass(frozen=True)
class SourceMeta:
    """What a frame source holds.

    ``kind`` is ``"video"`` or ``"images"``; ``codec`` the FFmpeg codec name (``"h264"``,
    ``"vp9"``, ``"mpeg4"``, ``"mjpeg"``, …) or the image format (``"jpeg"``, ``"png"``, …).
    ``duration_s`` is the span covered: last timestamp + one frame period.
    """

    path: str
    kind: str
    frames: int
    fps: float
    width: int
    height: int
    duration_s: float
    codec: str


@dataclass(frozen=True)
class Frame:
    """One frame: ``index`` (0-based), ``t_s`` seconds, ``image`` ``(H, W, 3)`` uint8 BGR (or
    the grey image, from ``frames(color=False)``), ``gray`` ``(H, W)`` uint8 (the module
    docstring; None where a frame was made without one)."""

    index: int
    t_s: float
    image: np.ndarray
    gray: np.ndarray | None = None

    def gray_image(self) -> np.ndarray:
        """What the frame is described from: ``gray``, else ``image`` turned grey."""
        if self.gray is not None:
            return self.gray
        if self.image.ndim == 2:
            return self.image
        return cv2.cvtColor(np.ascontiguousarray(self.image), cv2.COLOR_BGR2GRAY)


def natural_key(name: str) -> tuple[object, ...]:
    """Sort key putting ``img2`` before ``img10`` (digit runs compare as numbers)."""
    parts = re.split(r"(\d+)", name.lower())
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts))


def _check_fps(fps: float | None) -> None:
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise ConfigError("fps", f"must be a positive frame rate, got {fps}")


def _check_size(path: Path | str, width: int, height: int) -> None:
    if not (MIN_SIDE_PX <= width <= MAX_SIDE_PX and MIN_SIDE_PX <= height <= MAX_SIDE_PX):
        raise InputError(
            path,
            f"absurd frame size {width}x{height}: each side must be "
            f"{MIN_SIDE_PX}..{MAX_SIDE_PX} px",
        )
    if width * height > MAX_PIXELS:
        raise InputError(
            path,
            f"absurd frame size {width}x{height}: {width * height / 1e6:.0f} M pixels, "
            f"the limit is {MAX_PIXELS / 1e6:.0f} M",
        )


# --------------------------------------------------------------------------- probing
@dataclass(frozen=True)
class _VideoIndex:
    meta: SourceMeta
    pts: np.ndarray  # (F,) int presentation timestamps, sorted
    t_s: np.ndarray  # (F,) seconds from the first frame


def _looks_like_mp4(path: Path) -> bool:
    with path.open("rb") as fh:
        head = fh.read(12)
    return len(head) >= 8 and head[4:8] == b"ftyp"


def _open_container(path: Path) -> av.container.InputContainer:
    try:
        return av.open(str(path), "r")
    except (av.error.FFmpegError, UnicodeDecodeError, ValueError) as exc:
        if _looks_like_mp4(path):
            raise InputError(
                path,
                "MP4 without its index (moov atom): the file is truncated or was never finished",
            ) from None
        raise InputError(
            path, f"not a video file or unreadable ({exc.__class__.__name__})"
        ) from None


def _scan_video(path: Path, fps: float | None) -> _VideoIndex:
    if path.stat().st_size == 0:
        raise InputError(path, "empty file (0 bytes)")
    with _open_container(path) as box:
        if not box.streams.video:
            kinds: list[str] = sorted({str(s.type) for s in box.streams}) or ["nothing"]
            raise InputError(path, f"no video stream (the file holds {', '.join(kinds)})")
        stream = box.streams.video[0]
        codec = stream.codec_context.name
        width, height = int(stream.codec_context.width), int(stream.codec_context.height)
        _check_size(path, width, height)
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        tb = stream.time_base
        announced = int(stream.frames or 0)
        if not announced:
            dur = stream.duration * tb if stream.duration and tb else (box.duration or 0) / 1e6
            announced = round(float(dur) * float(rate)) if rate else 0
        pts: list[int] = []
        try:
            for packet in box.demux(stream):
                if packet.size and packet.pts is not None:
                    pts.append(int(packet.pts))
                elif packet.size:
                    pts.append(pts[-1] + 1 if pts else 0)
        except av.error.FFmpegError:
            pass  # a damaged tail: the count check below reports it
    n = len(pts)
    if n == 0:
        raise InputError(path, "zero frames: the video stream holds no pictures")
    if announced and n < announced - max(2, 0.02 * announced):
        raise InputError(
            path,
            f"truncated: the container announces {announced} frames but the data ends at frame {n}",
        )
    pts_arr = np.sort(np.asarray(pts, dtype=np.int64))
    if fps is not None:
        frame_rate, t = float(fps), np.arange(n) / float(fps)
    elif rate:
        frame_rate = float(rate)
        t = (pts_arr - pts_arr[0]) * float(tb) if tb else np.arange(n) / frame_rate
    else:
        raise InputError(path, "the container gives no frame rate: pass fps")
    meta = SourceMeta(
        path=str(path),
        kind="video",
        frames=n,
        fps=frame_rate,
        width=width,
        height=height,
        duration_s=float(t[-1]) + 1.0 / frame_rate,
        codec=codec,
    )
    return _VideoIndex(meta=meta, pts=pts_arr, t_s=np.asarray(t, dtype=np.float64))


def _list_images(folder: Path) -> list[Path]:
    files = [
        p
        for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith(".") and p.is_file()
    ]
    if not files:
        raise InputError(
            folder, f"empty image folder: no {'/'.join(e[1:] for e in IMAGE_EXTS)} files"
        )
    return sorted(files, key=lambda p: natural_key(p.name))


def _header_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from the image file's header (nothing decoded), None if unknown."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PIL.Image.DecompressionBombWarning)
            with PIL.Image.open(path) as im:
                return int(im.width), int(im.height)
    except PIL.Image.DecompressionBombError:  # Pillow will not even say the size
        limit = 2 * (PIL.Image.MAX_IMAGE_PIXELS or 0) / 1e6
        raise InputError(
            path,
            f"absurd frame size: the header announces over {limit:.0f} M pixels, "
            f"the limit is {MAX_PIXELS / 1e6:.0f} M",
        ) from None
    except (OSError, ValueError, SyntaxError, struct.error):
        return None  # not an image Pillow knows: cv2 below reports it


def _read_image(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    size = _header_size(path)
    if size is not None:
        if shape is not None and size != (shape[1], shape[0]):
            raise InputError(
                path,
                f"image is {size[0]}x{size[1]}, the folder's first image is {shape[1]}x{shape[0]}",
            )
        _check_size(path, *size)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        reason = "empty file (0 bytes)" if path.stat().st_size == 0 else "cannot decode image"
        raise InputError(path, f"unreadable image: {reason}")
    if shape is not None and img.shape[:2] != shape:
        raise InputError(
            path,
            f"image is {img.shape[1]}x{img.shape[0]}, the folder's first image is "
            f"{shape[1]}x{shape[0]}",
        )
    return img


def _scan_images(folder: Path, fps: float | None) -> tuple[SourceMeta, list[Path]]:
    files = _list_images(folder)
    for f in files:
        if f.stat().st_size == 0:
            raise InputError(f, "unreadable image: empty file (0 bytes)")
    first = _read_image(files[0])
    h, w = first.shape[:2]
    _check_size(files[0], w, h)
    rate = 1.0 if fps is None else float(fps)
    meta = SourceMeta(
        path=str(folder),
        kind="images",
        frames=len(files),
        fps=rate,
        width=w,
        height=h,
        duration_s=len(files) / rate,
        codec=_IMAGE_CODEC[files[0].suffix.lower()],
    )
    return meta, files


def probe(path: str | Path, *, fps: float | None = None, full: bool = False) -> SourceMeta:
    """Describe and validate a video file or image folder (errors in the module docstring).

    ``fps`` sets the rate of an image folder (default 1.0); for a video it overrides the
    container's rate and timestamps become ``index / fps``. ``full=True`` also decodes every
    frame (slow, thorough).
    """
    with open_source(path, fps=fps) as src:
        if full:
            for _ in src.frames(color=False):
                pass
        return src.meta


def open_source(path: str | Path, *, fps: float | None = None, threads: int = 0) -> FrameSource:
    """Open a video file or an image folder as a :class:`FrameSource` (validates it first);
    ``threads``: a video's decoding threads (0: FFmpeg's choice, one per core)."""
    _check_fps(fps)
    if threads < 0:
        raise ConfigError("threads", f"must be >= 0, got {threads}")
    p = Path(path)
    if not p.exists():
        raise InputError(p, "does not exist")
    if p.is_dir():
        meta, files = _scan_images(p, fps)
        return ImageFolderSource(meta, files)
    return VideoSource(_scan_video(p, fps), threads)


# --------------------------------------------------------------------------- sources
class FrameSource:
    """Common interface: ``meta``, ``frames(...)``, ``read(i)``, ``close()``; a context manager.

    Each ``frames()`` call decodes through its own file handle; ``read`` keeps one decoder
    positioned after the last frame it returned (a read a little ahead decodes forward, any
    other seeks to the key frame before the target). Not safe to share between threads.
    """

    meta: SourceMeta

    def frames(
        self, *, start: int = 0, stop: int | None = None, stride: int = 1, color: bool = True
    ) -> Iterator[Frame]:
        """Stream frames ``start, start + stride, …`` below ``stop`` (default: the end);
        ``color=False``: without their colour image (``image`` is the grey one)."""
        raise NotImplementedError

    def read(self, index: int) -> Frame:
        """The frame at ``index`` (random access)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release file handles (idempotent)."""

    def _range(self, start: int, stop: int | None, stride: int) -> range:
        if stride < 1:
            raise ConfigError("stride", f"must be >= 1, got {stride}")
        if start < 0:
            raise ConfigError("start", f"must be >= 0, got {start}")
        end = self.meta.frames if stop is None else min(int(stop), self.meta.frames)
        return range(int(start), end, int(stride))

    def _check_index(self, index: int) -> int:
        if not 0 <= index < self.meta.frames:
            raise ConfigError("index", f"frame {index} is outside 0..{self.meta.frames - 1}")
        return int(index)

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class ImageFolderSource(FrameSource):
    """Frames from an image folder (natural sort order)."""

    def __init__(self, meta: SourceMeta, files: list[Path]) -> None:
        self.meta = meta
        self.files = tuple(files)

    def _frame(self, i: int, color: bool = True) -> Frame:
        img = _read_image(self.files[i], (self.meta.height, self.meta.width))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return Frame(index=i, t_s=i / self.meta.fps, image=img if color else gray, gray=gray)

    def frames(
        self, *, start: int = 0, stop: int | None = None, stride: int = 1, color: bool = True
    ) -> Iterator[Frame]:
        for i in self._range(start, stop, stride):
            yield self._frame(i, color)

    def read(self, index: int) -> Frame:
        return self._frame(self._check_index(index))


class VideoSource(FrameSource):
    """Frames from a video file, decoded with PyAV; seeks to the key frame before a target."""

    def __init__(self, index: _VideoIndex, threads: int = 0) -> None:
        self.meta = index.meta
        self._threads = threads
        self._path = Path(index.meta.path)
        self._pts = index.pts
        self._t_s = index.t_s
        self._index_of = {int(p): i for i, p in enumerate(index.pts)}
        self._reader: Generator[Frame, None, None] | None = None
        self._next = 0

    def _decode(
        self, start: int, seek: bool = True, color: bool = True
    ) -> Generator[Frame, None, None]:
        """Frames ``start, start + 1, …`` until the data ends; raises on early end or bad data.

        If a seek lands past ``start`` (a container with a poor index), decoding restarts
        from the beginning of the file instead.
        """
        n = self.meta.frames
        box = _open_container(self._path)
        expect = start
        try:
            stream = box.streams.video[0]
            stream.thread_type = "AUTO"
            if self._threads:
                stream.codec_context.thread_count = self._threads
            if start > 0 and seek:
                box.seek(int(self._pts[start]), stream=stream, backward=True, any_frame=False)
            last = -1
            for vf in box.decode(stream):
                i = self._index_of.get(int(vf.pts), last + 1) if vf.pts is not None else last + 1
                if last == -1 and i > start and seek and start > 0:
                    box.close()
                    yield from self._decode(start, seek=False, color=color)
                    return
                last = i
                if i < start:
                    continue
                if i >= n:
                    break
                expect = i + 1
                gray = luma(vf)
                image = vf.to_ndarray(format="bgr24") if color else gray
                yield Frame(index=i, t_s=float(self._t_s[i]), image=image, gray=gray)
        except av.error.FFmpegError as exc:
            raise InputError(
                self._path,
                f"decoding failed at frame {expect} of {n} ({exc.__class__.__name__}): "
                "the file is truncated or corrupt",
            ) from None
        finally:
            box.close()
        if expect < n:
            raise InputError(
                self._path,
                f"truncated: decoding ended at frame {expect} of the {n} the container holds",
            )

    def frames(
        self, *, start: int = 0, stop: int | None = None, stride: int = 1, color: bool = True
    ) -> Iterator[Frame]:
        wanted = self._range(start, stop, stride)
        if not wanted:
            return
        gen = self._decode(wanted.start, color=color)
        try:
            for frame in gen:
                if frame.index >= wanted.stop:
                    break
                if (frame.index - wanted.start) % wanted.step == 0:
                    yield frame
        finally:
            gen.close()

    def read(self, index: int) -> Frame:
        i = self._check_index(index)
        if self._reader is None or not (self._next <= i <= self._next + _SEEK_AHEAD_FRAMES):
            self.close()
            self._reader = self._decode(i)
        for frame in self._reader:
            self._next = frame.index + 1
            if frame.index >= i:
                return frame
        self._reader = None
        raise InputError(self._path, f"frame {i} could not be decoded")

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
