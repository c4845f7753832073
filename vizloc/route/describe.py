"""Decode and describe query frames in a child process, so the filter has a core of its own.

Decoding (PyAV) and describing (OpenCV) each release the GIL only inside their C calls; run
on a thread beside a filter that makes many small NumPy calls, they spend most of their time
waiting for the GIL (measured: a Python loop on another thread cuts PyAV's decode rate by
3–5×). In a child process (:func:`vizloc.run.child_iter.iterate_in_child`) decode + describe and
the filter really run side by side on two cores. Errors in the child come back as the same
:class:`InputError` or :class:`ConfigError`; closing the iterator early kills the child.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.allocator import keep_freed_memory
from vizloc.io.sources import Frame, open_source
from vizloc.route.preprocess import fit_aspect
from vizloc.route.scorers import Scorer
from vizloc.route.scoring import make_scorer
from vizloc.run.child_iter import iterate_in_child

# Frames read ahead of the filter (a prepared query is ~0.4 MB: ~13 MB at most). The pipe
# alone holds two: a filter busy for a few frames (a step scoring the whole map) parked the
# child, and its decoding was lost time (measured: 8 % of the pipeline's rate).
READ_AHEAD_FRAMES = 32

# Placeholder image of the frames this module yields: the pixels stay in the child.
NO_PIXELS = np.zeros((0, 0, 3), np.uint8)
NO_PIXELS.flags.writeable = False


def described_frames(
    path: str | Path,
    scorer: Scorer,
    *,
    fps: float | None = None,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
    prepare: bool = False,
    scale: float = 1.0,
    aspect: float | None = None,
) -> Generator[tuple[Frame, Any], None, None]:
    """``(frame, scorer.describe(frame.image))`` for each frame, computed in a child process.

    The yielded frames carry :data:`NO_PIXELS` instead of their image. The descriptors are
    the ones the parent would compute (same code, same libraries). ``prepare``: yield
    :func:`scoring_query` instead (the query side of the scoring done in the child too).
    """
    # The scorer's name and config, not the scorer: it caches arrays of the map it scored.
    items = iterate_in_child(
        "vizloc.route.describe:describe_source",
        str(path),
        fps,
        int(start),
        None if stop is None else int(stop),
        int(stride),
        scorer.name,
        scorer.cfg,
        prepare,
        float(scale),
        None if aspect is None else float(aspect),
        read_ahead=READ_AHEAD_FRAMES,
    )
    try:
        for index, t_s, desc in items:
            yield Frame(index=index, t_s=t_s, image=NO_PIXELS), desc
    finally:
        items.close()


def describe_source(
    path: str,
    fps: float | None,
    start: int,
    stop: int | None,
    stride: int,
    scorer_name: str,
    scorer_cfg: Any,
    prepare: bool = False,
    scale: float = 1.0,
    aspect: float | None = None,
) -> Iterator[tuple[int, float, Any]]:
    """``(index, t_s, descriptor or scoring query)`` of each frame (what the child computes)."""
    keep_freed_memory()
    # The other core computes the filter: OpenCV's worker threads would only wait for it
    # (measured: the child's kernel time 0.75 → 0.3 ms per frame, spent spinning).
    cv2.setNumThreads(1)
    scorer = make_scorer(scorer_name, scorer_cfg)
    # One decoding thread, and no colour image: the child has one core's worth of time (the
    # filter computes on the other), FFmpeg's second thread would wait for the filter's core,
    # and the grey image is all a descriptor needs (measured on 640×480 H.264, this function
    # and the pickling: 4.7 → 3.7 ms of CPU per frame, medians of 5 runs in turn).
    with open_source(path, fps=fps, threads=1) as src:
        for frame in src.frames(start=start, stop=stop, stride=stride, color=False):
            desc = np.ascontiguousarray(
                describe_at(scorer, frame.gray_image(), scale, aspect), np.float32
            )
            yield (
                int(frame.index),
                float(frame.t_s),
                scoring_query(scorer, desc) if prepare else desc,
            )


def describes_at_scale(scorer: Scorer) -> bool:
    """Whether ``scorer`` describes a frame at a query scale (``combined``)."""
    return bool(getattr(scorer, "describes_at_scale", False))


def describe_at(
    scorer: Scorer, image: np.ndarray, scale: float, aspect: float | None = None
) -> np.ndarray:
    """``scorer.describe(image)`` at the query ``scale`` (``LocalizeConfig.query_scale``),
    the image first fitted to the map's ``aspect`` ratio (width / height) when one is given
    (:func:`~vizloc.route.preprocess.fit_aspect`; ``LocalizeConfig.query_aspect``). At scale
    1 and no aspect, every scorer's own description."""
    if aspect is not None:
        image = fit_aspect(image, aspect)
    if scale == 1.0:
        return scorer.describe(image)
    return scorer.describe(image, scale=scale)  # type: ignore[call-arg]


def scoring_query(scorer: Scorer, descriptor: np.ndarray) -> Any:
    """What ``scorer.score`` takes for a frame's descriptor: the descriptor itself, or, for a
    scorer with a ``prepare`` method (``combined``), the descriptor with the query side of the
    scoring done (the same K; done where the frame is described, so the filter's process
    does not: a quarter of the ``combined`` scoring)."""
    prepare = getattr(scorer, "prepare", None)
    return descriptor if prepare is None else prepare(descriptor)
