"""A localization run's steps as store records, computed here or in a child process.

The web app's run jobs are threads of the server; a filter step makes many small NumPy calls
and holds the GIL most of the time, so two runs computing at once, and the requests of the
people scrubbing them, would take turns on one core. :func:`records_in_child` computes the
steps in a child process (:mod:`vizloc.run.child_iter`) and hands the parent each step's store
record with the checkpoint after it; :func:`records_here` is the same on the caller's thread.
Both give the same records: the child runs :func:`vizloc.route.engine.localize_steps` on the same
map, configuration and checkpoint.
"""

from __future__ import annotations

from collections.abc import Generator
from pathlib import Path
from typing import Any

from vizloc.io.sources import FrameSource, open_source
from vizloc.route.engine import (
    LocalizeConfig,
    LocalizeContext,
    localize_steps,
    make_context,
    make_truth,
)
from vizloc.route.keyframes import load_map
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.child_iter import iterate_in_child

Records = Generator[tuple[dict[str, Any], Checkpoint], None, None]


def records_here(ctx: LocalizeContext, src: FrameSource, start: Checkpoint) -> Records:
    """``(step record, checkpoint after it)`` of the run from ``start`` on, on this thread."""
    steps = localize_steps(ctx, src, start)
    try:
        for step, after in steps:
            yield step.to_record(), after
    finally:
        steps.close()


def records_in_child(
    map_dir: Path,
    cfg: LocalizeConfig,
    truth: str | None,
    tolerance: float | None,
    query: Path,
    start: Checkpoint,
) -> Records:
    """What :func:`records_here` yields, computed in a child process (closing it kills it)."""
    items = iterate_in_child(
        "vizloc.run.worker:_child_records",
        str(map_dir),
        cfg,
        truth,
        tolerance,
        str(query),
        start,
    )
    try:
        yield from items
    finally:
        items.close()


def _child_records(
    map_dir: str,
    cfg: LocalizeConfig,
    truth: str | None,
    tolerance: float | None,
    query: str,
    start: Checkpoint,
) -> Records:
    kmap = load_map(map_dir)
    ctx = make_context(kmap, cfg, make_truth(kmap, truth, tolerance))
    with open_source(query, fps=cfg.fps) as src:
        yield from records_here(ctx, src, start)
