"""Video clips of a run's steps: one frame per stored step, H.264 in MP4.

A clip is the steps ``first … last`` (both included) of a run folder's store, painted by the
run kind's :class:`~vizloc.run.kinds.FramePainter` (:func:`vizloc.run.kinds.clip_painter`; the
visual painter is :mod:`vizloc.route.clip`, the SLAM one :mod:`vizloc.slam.clip`) in a
``layout`` (:data:`LAYOUTS`) at ``fps`` frames per second, so frame ``i`` of the video is step
``first + i``. Frames are painted and encoded one at a time: memory does not grow with the
clip's length.

* :func:`clip_range` checks a request against the stored steps (a ConfigError names the
  parameter; :class:`StepsNotStored` is a range past the newest step of a run still
  computing — it will exist later, so it is not a bad request);
* :func:`clip_frames` yields the frames, reporting progress and stopping when asked;
* :func:`stream_clip` is the fragmented MP4 as byte chunks (the dashboard streams them);
* :func:`write_clip` writes an MP4 file atomically (``vizloc clip``).

A stored step never changes, so a clip of a run that is still computing is exactly the clip
of those steps once it ends.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vizloc.errors import ConfigError, VizlocError
from vizloc.io.prefetch import prefetch
from vizloc.io.videoio import stream_mp4, write_video
from vizloc.run.kinds import clip_painter
from vizloc.run.store import RunStore

LAYOUTS = ("present", "panels")
DEFAULT_FPS = 8.0
MIN_FPS = 0.5  # a step every 2 s at the slowest (the encoder's time base needs a sane rate)
MAX_FPS = 60.0  # a clip is one frame per step: faster than this is no longer watchable


PRESET = "superfast"  # libx264: twice veryfast's speed here for ~30 % more bytes (bench/clip.py)
PAINT_AHEAD = 4  # frames painted ahead of the encoder (2.7 MB each at 1280×720)


class StepsNotStored(VizlocError):
    """A clip reaches past the newest stored step of a run that is still computing."""


@dataclass(frozen=True)
class ClipRange:
    """What a clip shows: steps ``first … last`` (included) at ``fps``, in ``layout``."""

    first: int
    last: int
    fps: float
    layout: str

    @property
    def frames(self) -> int:
        return self.last - self.first + 1


def clip_range(
    stored: int,
    first: int | None = None,
    last: int | None = None,
    fps: float = DEFAULT_FPS,
    layout: str = "present",
    active: bool = False,
) -> ClipRange:
    """The clip of steps ``first … last`` of a run with ``stored`` steps, checked.

    ``first`` defaults to 0 and ``last`` to the newest stored step. ``active``: the run is
    still computing, so a ``last`` beyond the stored steps raises :class:`StepsNotStored`
    (naming the newest step) instead of a ConfigError.
    """
    if layout not in LAYOUTS:
        raise ConfigError(
            "layout", f"unknown layout {layout!r}: expected one of {', '.join(LAYOUTS)}"
        )
    if not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise ConfigError(
            "fps", f"must be from {MIN_FPS:g} to {MAX_FPS:g} frames per second, got {fps}"
        )
    if stored == 0:
        if active:
            raise StepsNotStored("the run has no stored step yet")
        raise ConfigError("from", "the run has no steps")
    lo = 0 if first is None else int(first)
    hi = stored - 1 if last is None else int(last)
    if lo < 0:
        raise ConfigError("from", f"must be ≥ 0, got {lo}")
    if hi < lo:
        raise ConfigError("to", f"must be ≥ from ({lo}), got {hi}")
    if hi >= stored:
        if active:
            raise StepsNotStored(
                f"step {hi} is not computed yet: the run is still computing and its newest "
                f"step is {stored - 1}; ask for to ≤ {stored - 1} or wait until it ends"
            )
        raise ConfigError("to", f"the run has steps 0 … {stored - 1}, got {hi}")
    return ClipRange(lo, hi, float(fps), layout)


class ClipCancelled(VizlocError):
    """The clip was stopped before its last frame (a cancel, a client that left)."""


def clip_frames(
    store: RunStore,
    clip: ClipRange,
    progress: Callable[[int], None] | None = None,
    cancel: threading.Event | None = None,
) -> Iterator[np.ndarray]:
    """The clip's frames, one per step; ``progress(i)`` after frame ``i`` (1-based count) is
    painted; raises :class:`ClipCancelled` when ``cancel`` is set between two frames."""
    painter = clip_painter(store, clip.layout, (clip.first, clip.last))
    try:
        for i, k in enumerate(range(clip.first, clip.last + 1)):
            if cancel is not None and cancel.is_set():
                raise ClipCancelled(f"the clip was cancelled after {i} of {clip.frames} frames")
            frame = painter.paint(k)
            if progress is not None:
                progress(i + 1)
            yield frame
    finally:
        painter.close()


def stream_clip(
    store: RunStore,
    clip: ClipRange,
    progress: Callable[[int], None] | None = None,
    cancel: threading.Event | None = None,
) -> Iterator[bytes]:
    """The clip as fragmented-MP4 byte chunks (:func:`vizloc.io.videoio.stream_mp4`); closing
    the iterator stops the painter and the encoder."""
    return stream_mp4(_painted(store, clip, progress, cancel), clip.fps, preset=PRESET)


def _painted(
    store: RunStore,
    clip: ClipRange,
    progress: Callable[[int], None] | None,
    cancel: threading.Event | None = None,
) -> Iterator[np.ndarray]:
    """The frames painted on a thread of their own, a few ahead of the encoder (numpy, OpenCV
    and x264 release the GIL: painting and encoding overlap on two cores)."""
    return prefetch(clip_frames(store, clip, progress, cancel), depth=PAINT_AHEAD)


def write_clip(
    store: RunStore,
    clip: ClipRange,
    out: str | Path,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Write the clip to the MP4 file ``out`` (written under a temporary name and renamed at
    the end: an error or a Ctrl-C leaves no file); returns the frame count."""
    p = Path(out)
    if p.suffix.lower() != ".mp4":
        raise ConfigError("-o", f"the clip is an MP4 file: name it *.mp4, got {p.name}")
    return write_video(p, _painted(store, clip, progress), clip.fps, "h264", preset=PRESET)
