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
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vizloc.configs import apply_mapping
from vizloc.errors import InputError
from vizloc.slam.pf_slam import SlamConfig

# parameters that were renamed: their old names are still read (files and stores written before)
RENAMED = {"resample_ess_ratio": "resample_ess_fraction"}


def config_from_mapping(values: Mapping[str, Any], base: SlamConfig | None = None) -> SlamConfig:
    """A :class:`SlamConfig` with ``values`` (nested mapping) applied over ``base``."""
    return apply_mapping(base or SlamConfig(), values, renamed=RENAMED)


def load_params(path: str | Path, base: SlamConfig | None = None) -> SlamConfig:
    """Read a parameter file (see module docstring) into a :class:`SlamConfig`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    try:
        if path.suffix == ".json":
            values = json.loads(text)
        else:
            values = tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, exc.msg, exc.lineno) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, str(exc)) from None
    if not isinstance(values, dict):
        raise InputError(path, "must hold a table (object) of parameters")
    return config_from_mapping(values, base)


def config_to_dict(cfg: SlamConfig) -> dict[str, Any]:
    """The configuration as a JSON-able nested dict (for run metadata)."""
    return dataclasses.asdict(cfg)
