"""The scorers by name: what a configuration's ``scorer`` says (:data:`SCORER_NAMES`), made
with :func:`make_scorer` (``combined``, :mod:`vizloc.route.scorers_robust`; ``patch-sad`` and
``edge-ncc``, :mod:`vizloc.route.scorers`)."""

from __future__ import annotations

from typing import Any

from vizloc.errors import ConfigError
from vizloc.route.scorers import (
    EdgeNccConfig,
    EdgeNccScorer,
    PatchSadConfig,
    PatchSadScorer,
    Scorer,
)
from vizloc.route.scorers_robust import CombinedConfig, CombinedScorer

SCORER_NAMES = ("combined", "patch-sad", "edge-ncc")


def make_scorer(name: str, cfg: Any = None) -> Scorer:
    """The scorer called ``name`` (one of :data:`SCORER_NAMES`) with ``cfg`` or its defaults."""
    if name == "combined":
        if cfg is not None and not isinstance(cfg, CombinedConfig):
            raise ConfigError("cfg", f"combined takes a CombinedConfig, got {type(cfg).__name__}")
        return CombinedScorer(cfg)
    if name == "edge-ncc":
        if cfg is not None and not isinstance(cfg, EdgeNccConfig):
            raise ConfigError("cfg", f"edge-ncc takes an EdgeNccConfig, got {type(cfg).__name__}")
        return EdgeNccScorer(cfg)
    if name == "patch-sad":
        if cfg is not None and not isinstance(cfg, PatchSadConfig):
            raise ConfigError("cfg", f"patch-sad takes a PatchSadConfig, got {type(cfg).__name__}")
        return PatchSadScorer(cfg)
    raise ConfigError("scorer", f"unknown scorer {name!r}; choose one of {', '.join(SCORER_NAMES)}")
