"""Run kinds as the run driver sees them, and the registry that finds a kind by its name.

A kind (visual route localization, PF-SLAM) is one module that provides :class:`RunKind`
objects; the driver (:mod:`vizloc.run.driver`), the run folders (:mod:`vizloc.run.folder`),
resume and the dashboard use nothing else of it. A kind module defines:

``NAME``
    the kind's name, as in a store's ``meta["kind"]``;
``STATE_TYPES``
    the dataclasses its filter state is made of (what a checkpoint may construct);
``from_meta(meta, worker="thread") -> RunKind``
    the run again from its store's metadata (resume, dashboard recovery);
``config_of(meta)``
    the run's configuration dataclass;
``track_of(store)``
    what the run is compared on (:class:`vizloc.run.compare.Track`);
``FORK_FIXED``, ``fork_config(meta, params)``, ``forked(meta, params, worker)``
    what a fork cannot change (dotted keys or their first part), the stored configuration of a
    fork with ``params`` over the run's (a ConfigError names a bad key), and the fork's run
    (:mod:`vizloc.run.fork`);
``clip_painter(store, layout, steps)``, ``step_numbers(store)``
    the :class:`FramePainter` of the run's video clips (:mod:`vizloc.media.clip`), and every
    step's numbers as the run player shows them (the offline bundle, :mod:`vizloc.media.bundle`).

The registry maps a name to the module by import string, so this layer never imports the
kinds above it; a third kind is one more line in :data:`KIND_MODULES`.
"""

from __future__ import annotations

import importlib
from collections.abc import Generator, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np

from vizloc.configs import flat
from vizloc.errors import VizlocError
from vizloc.run.checkpoint import Checkpoint, StateTypes
from vizloc.run.compare import Track
from vizloc.run.store import RunStore

KIND_MODULES: dict[str, str] = {
    "visual": "vizloc.route.run",
    "slam": "vizloc.slam.run_slam",
}

Record = dict[str, Any]


class RunKind(Protocol):
    """One run of one kind: what it computes and how its folder is finished."""

    @property
    def name(self) -> str:
        """The kind's name (``meta["kind"]``)."""
        ...

    @property
    def state_types(self) -> StateTypes:
        """The dataclasses of its filter state (what its checkpoints may construct)."""
        ...

    @property
    def compress(self) -> tuple[str, ...]:
        """The record arrays the store zlib-compresses."""
        ...

    def meta(self) -> dict[str, Any]:
        """The store's metadata at creation: ``kind``, the absolute ``inputs``, ``config``,
        ``seed``, ``status`` and whatever the kind's readers need."""
        ...

    def fingerprint(self) -> str:
        """A short hash of what decides the steps (a checkpoint of another run is refused)."""
        ...

    def initial(self) -> Checkpoint:
        """Step 0: the seeded filter state before the first input."""
        ...

    def total(self) -> int:
        """How many steps the whole run makes."""
        ...

    def steps(self, start: Checkpoint) -> Generator[tuple[Record, Checkpoint], None, None]:
        """``(store record, checkpoint after it)`` of the steps from ``start`` on; closing the
        iterator stops the computation (a child process, a decoder thread)."""
        ...

    def exports(
        self, folder: Path, store: RunStore, last: Checkpoint, timing: Mapping[str, float]
    ) -> dict[str, Any]:
        """Write the run folder's exports from the finished (or stopped) store; the metrics."""
        ...


class FramePainter(Protocol):
    """Draws one video frame per stored step of a run (a kind's ``clip_painter``)."""

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` of every frame (even numbers)."""
        ...

    def paint(self, k: int) -> np.ndarray:
        """``(height, width, 3)`` uint8 BGR frame of step ``k`` (fastest in increasing k)."""
        ...

    def close(self) -> None:
        """Release the files it reads (videos)."""
        ...


def kind_module(name: str) -> ModuleType:
    """The module of the kind ``name``."""
    path = KIND_MODULES.get(name)
    if path is None:
        raise VizlocError(f"unknown run kind {name!r}; known: {', '.join(KIND_MODULES)}")
    return importlib.import_module(path)


def from_meta(meta: Mapping[str, Any], worker: str = "thread") -> RunKind:
    """The run described by a store's metadata (its kind's ``from_meta``)."""
    run: RunKind = kind_module(str(meta.get("kind", "visual"))).from_meta(meta, worker=worker)
    return run


def config_view(meta: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """A run's whole configuration by dotted key, and the keys (or key prefixes) a fork
    cannot change."""
    module = kind_module(str(meta.get("kind", "visual")))
    return flat(module.config_of(meta)), list(module.FORK_FIXED)


def fork_config(meta: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """The stored configuration of a fork of the run of ``meta`` with ``params`` (checked)."""
    cfg: dict[str, Any] = kind_module(str(meta.get("kind", "visual"))).fork_config(meta, params)
    return cfg


def track_of(store: RunStore) -> Track:
    """What the run in ``store`` is compared on (its kind's ``track_of``)."""
    track: Track = kind_module(str(store.meta.get("kind", "visual"))).track_of(store)
    return track


def clip_painter(store: RunStore, layout: str, steps: tuple[int, int]) -> FramePainter:
    """The frame painter of the run in ``store`` for ``layout`` over the steps ``steps``
    (first, last), from its kind's ``clip_painter``."""
    painter: FramePainter = kind_module(str(store.meta.get("kind", "visual"))).clip_painter(
        store, layout, steps
    )
    return painter


def step_numbers(store: RunStore) -> dict[str, Any]:
    """Every step's numbers as the run player shows them (its kind's ``step_numbers``)."""
    out: dict[str, Any] = kind_module(str(store.meta.get("kind", "visual"))).step_numbers(store)
    return out


def state_types(name: str) -> StateTypes:
    """The state types of the kind ``name`` (to read its checkpoints)."""
    types: StateTypes = kind_module(name).STATE_TYPES
    return types
