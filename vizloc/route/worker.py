"""A visual run's steps as store records, computed on the caller's thread or in a child process.

A filter step makes many small NumPy calls and holds the GIL most of the time, so runs
computing in a server's threads would take turns on one core with the requests of the people
scrubbing them. :func:`records_in_child` computes the steps in a child process
(:mod:`vizloc.run.child_iter`) and hands the parent each step's store record with the
checkpoint after it; :func:`records_here` is the same on the caller's thread. Both give the
same records. This module imports nothing of the report (matplotlib): a child starts fast.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping
from pathlib import Path
from typing import Any

from vizloc.io.sources import open_source
from vizloc.route.engine import LocalizeConfig, LocalizeContext, localize_steps, make_context
from vizloc.route.keyframes import load_map
from vizloc.route.speed import load_speed_csv
from vizloc.route.truth import make_truth
from vizloc.route.truthfiles import query_frame_count
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.child_iter import iterate_in_child

Records = Generator[tuple[dict[str, Any], Checkpoint], None, None]


def records_here(ctx: LocalizeContext, query: str | Path, start: Checkpoint) -> Records:
    """``(step record, checkpoint after it)`` of the run from ``start`` on, on this thread."""
    with open_source(query, fps=ctx.cfg.fps) as src:
        steps = localize_steps(ctx, src, start)
        try:
            for step, after in steps:
                yield step.to_record(), after
        finally:
            steps.close()


def records_in_child(
    inputs: Mapping[str, Any], cfg: LocalizeConfig, seed: int, start: Checkpoint
) -> Records:
    """What :func:`records_here` yields, computed in a child process (closing it kills it).

    A filter step makes many small NumPy calls and holds the GIL most of the time, so runs
    computing in a server's threads would take turns on one core with the requests of the
    people scrubbing them; a child computes on its own.
    """
    items = iterate_in_child("vizloc.route.worker:child_records", dict(inputs), cfg, seed, start)
    try:
        yield from items
    finally:
        items.close()


def child_records(
    inputs: dict[str, Any], cfg: LocalizeConfig, seed: int, start: Checkpoint
) -> Records:
    kmap = load_map(inputs["map"])
    odometry = None if inputs["odometry"] is None else load_speed_csv(inputs["odometry"])
    frames = query_frame_count(inputs["query"], cfg.fps)
    truth = make_truth(kmap, inputs["truth"], inputs["tolerance"], frames)
    ctx = make_context(kmap, cfg, truth, odometry)
    yield from records_here(ctx, inputs["query"], start)
