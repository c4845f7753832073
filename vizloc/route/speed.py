"""Speed files for the route filter's motion model: CSV with header ``t_s,speed_mps``.

Rows are a time in seconds from the query's first frame and the vehicle's speed there
(increasing times, finite speeds ≥ 0); the filter interpolates between them
(:class:`vizloc.route.engine.OdometrySpeed`).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from vizloc.errors import InputError
from vizloc.route.engine import OdometrySpeed


def load_speed_csv(path: str | Path) -> OdometrySpeed:
    """Read a speed/odometry CSV with header ``t_s,speed_mps`` (increasing times)."""
    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(p, "empty file")
        cols = [h.strip() for h in header]
        if "t_s" not in cols or "speed_mps" not in cols:
            raise InputError(p, f"header must have t_s and speed_mps, got {cols}", 1)
        it, iv = cols.index("t_s"), cols.index("speed_mps")
        t: list[float] = []
        v: list[float] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                tt, vv = float(row[it]), float(row[iv])
            except (ValueError, IndexError):
                raise InputError(
                    p, f"bad row {row!r}: need numbers for t_s and speed_mps", line_no
                ) from None
            if not (np.isfinite(tt) and np.isfinite(vv)) or vv < 0:
                raise InputError(
                    p, f"t_s must be finite and speed_mps finite and >= 0, got {row!r}", line_no
                )
            if t and tt <= t[-1]:
                raise InputError(p, f"t_s {tt} does not increase (previous {t[-1]})", line_no)
            t.append(tt)
            v.append(vv)
    if len(t) < 2:
        raise InputError(p, "need at least 2 speed rows")
    return OdometrySpeed(np.asarray(t), np.asarray(v))
