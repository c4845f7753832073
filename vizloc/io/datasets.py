"""Where the public datasets live (Gardens Point, Nordland, CARMEN, Intel raw).

The folder is named by the ``VIZLOC_DATASETS`` environment variable; without it, vizloc looks
for ``shared/data`` beside the working tree (``../shared/data`` from the repository root or any
parent of the current directory). The data is only ever read from there, never copied.
"""

from __future__ import annotations

import os
from pathlib import Path

from vizloc.errors import VizlocError

ENV_VAR = "VIZLOC_DATASETS"


def datasets_root(explicit: str | Path | None = None) -> Path:
    """Return the datasets folder, or raise :class:`VizlocError` saying how to set it."""
    if explicit is not None:
        root = Path(explicit)
        if not root.is_dir():
            raise VizlocError(f"{root}: datasets folder does not exist")
        return root
    env = os.environ.get(ENV_VAR)
    if env:
        root = Path(env)
        if not root.is_dir():
            raise VizlocError(f"{ENV_VAR}={env}: datasets folder does not exist")
        return root
    here = Path(__file__).resolve().parent
    for start in (Path.cwd().resolve(), here):
        for parent in (start, *start.parents):
            candidate = parent / "shared" / "data"
            if (candidate / "SOURCES.md").is_file():
                return candidate
            sibling = parent.parent / "shared" / "data"
            if (sibling / "SOURCES.md").is_file():
                return sibling
    raise VizlocError(
        f"no datasets folder found: set {ENV_VAR} to the folder holding "
        "gardens_point_walking/, nordland_trimmed/, carmen_2d_laser/ and intel_lab_raw/"
    )
