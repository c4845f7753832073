"""The key frames of a map build in progress, as the builder selects them.

The builder reports each key frame it adds (:class:`vizloc.route.keyframes.BuildProgress`); the
job keeps their positions here, and the JPEG thumbnails of the most recent ones, so the map
page can draw the route and show the latest key frames while the build runs. Memory stays
bounded: positions are a few numbers per key frame, thumbnails are kept for the last
:data:`KEEP_THUMBNAILS` only (the finished map has them all on disk).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any

from vizloc.route.keyframes import BuildProgress

KEEP_THUMBNAILS = 48


class LiveKeyframes:
    """Thread-safe record of the key frames selected so far by one build."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._s_m: list[float] = []
        self._xy_m: list[tuple[float, float]] = []
        self._frame: list[int] = []
        self._thumbs: OrderedDict[int, bytes] = OrderedDict()

    def add(self, p: BuildProgress) -> None:
        """Record the key frame ``p`` reports, if it reports one."""
        if p.keyframe_index is None or p.keyframe_s_m is None or p.keyframe_xy_m is None:
            return
        with self._lock:
            self._s_m.append(p.keyframe_s_m)
            self._xy_m.append(p.keyframe_xy_m)
            self._frame.append(-1 if p.keyframe_frame is None else p.keyframe_frame)
            if p.keyframe_jpeg is not None:
                self._thumbs[p.keyframe_index] = p.keyframe_jpeg
                while len(self._thumbs) > KEEP_THUMBNAILS:
                    self._thumbs.popitem(last=False)

    def snapshot(self) -> dict[str, Any]:
        """The key frames so far, in the shape of a built map's key-frame listing."""
        with self._lock:
            return {
                "count": len(self._s_m),
                "s_m": list(self._s_m),
                "xy_m": [list(p) for p in self._xy_m],
                "frame_index": list(self._frame),
                "thumbnails": list(self._thumbs),
            }

    def thumbnail(self, k: int) -> bytes | None:
        """The JPEG of key frame ``k`` if it is one of the recent ones kept."""
        with self._lock:
            return self._thumbs.get(k)
