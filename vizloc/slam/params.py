"""SLAM parameters from a file: JSON (``.json``) or TOML (anything else), nested like SlamConfig.

Example (TOML)::

    n_particles = 100
    beta = 0.5
    [motion]
    sigma_xy_m = 0.01
    [grid]
    cell_m = 0.05
    [match]
    shifts_xy = 9

Unknown keys raise :class:`~vizloc.errors.ConfigError` naming the key (``grid.cel_m``); a file
that does not parse raises :class:`~vizloc.errors.InputError` naming the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vizloc.configs import apply_mapping, read_table
from vizloc.slam.pf_slam import SlamConfig


def config_from_mapping(values: Mapping[str, Any], base: SlamConfig | None = None) -> SlamConfig:
    """A :class:`SlamConfig` with ``values`` (nested mapping) applied over ``base``."""
    return apply_mapping(base or SlamConfig(), values)


def load_params(path: str | Path, base: SlamConfig | None = None) -> SlamConfig:
    """Read a parameter file (see module docstring) into a :class:`SlamConfig`."""
    return config_from_mapping(read_table(path), base)


def config_to_dict(cfg: SlamConfig) -> dict[str, Any]:
    """The configuration as a JSON-able nested dict (for run metadata)."""
    return dataclasses.asdict(cfg)
