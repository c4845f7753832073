"""A sweep spec (TOML): cases, parameter overrides, seeds, a goal; checked before any trial runs.

Example::

    seeds = [0, 1]

    [[case]]
    name = "gp-day"
    map_source = "gardens_point_walking/day_left"   # a map is built once per map_source + map
    map = { spacing_m = 1.0 }
    query = "gardens_point_walking/day_right"
    truth = "index"                                 # or a track / correspondence file
    tolerance = 2

    [[case]]
    name = "aces"
    log = "carmen_2d_laser/aces-corrected.log.gz"   # a PF-SLAM case
    odometry_noise = [0.03, 0.01]
    max_scans = 200

    [base]                                          # over every trial's defaults (optional)
    "filter.n_particles" = 1000

    [grid]                                          # every combination, × seeds, × cases
    scorer = ["patch-sad", "edge-ncc"]
    "filter.likelihood_lambda" = [0.3, 0.6]

    [goal]                                          # what summary.md counts (optional)
    metric = "fraction_within_tolerance"
    at_least = 0.9                                  # or at_most = 0.3

Instead of ``[grid]``, ``[[variant]]`` tables list the parameter sets one by one. Parameters are
the keys of the case kind's configuration (``LocalizeConfig`` for a visual case, ``SlamConfig``
for a SLAM case), dotted or nested; every one is checked against every case it applies to.
Paths are absolute, or relative to the spec's folder, or else to the datasets folder
(``$VIZLOC_DATASETS``): a spec of the public datasets runs from any folder. An unknown key, a
parameter that does not exist, an empty grid or a missing file is an error naming it.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vizloc.configs import apply_mapping, read_table
from vizloc.errors import ConfigError
from vizloc.io.datasets import datasets_root
from vizloc.route.engine import LocalizeConfig
from vizloc.route.keyframes import MapBuildConfig
from vizloc.slam.pf_slam import SlamConfig

TOP_KEYS = ("seeds", "case", "base", "grid", "variant", "goal")
CASE_KEYS = {
    "visual": ("name", "map_source", "map", "map_dir", "query", "truth", "tolerance"),
    "slam": ("name", "log", "odometry_noise", "max_scans"),
}


@dataclass(frozen=True)
class Case:
    """One drive (or laser log) of a sweep, with what its runs need."""

    name: str
    kind: str  # "visual" | "slam"
    query: Path | None = None
    map_source: Path | None = None
    map: dict[str, Any] = field(default_factory=dict)  # MapBuildConfig fields
    map_dir: Path | None = None
    truth: str | None = None  # "index", a file path, or None
    tolerance: float | None = None
    log: Path | None = None
    odometry_noise: tuple[float, float] | None = None
    max_scans: int | None = None


@dataclass(frozen=True)
class Trial:
    """One run of a sweep: a case, a parameter set (its index in the spec's sets), a seed."""

    id: str
    case: Case
    params_index: int
    params: dict[str, Any]  # the grid's values of this trial, by dotted key
    seed: int


@dataclass(frozen=True)
class Goal:
    metric: str
    at_least: float | None = None
    at_most: float | None = None

    def met(self, value: Any) -> bool:
        if not isinstance(value, int | float):
            return False
        if self.at_least is not None and value < self.at_least:
            return False
        return not (self.at_most is not None and value > self.at_most)


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    seeds: list[int]
    cases: list[Case]
    base: dict[str, Any]
    param_sets: list[dict[str, Any]]  # dotted key → value, one dict per set
    keys: list[str]  # the dotted keys that vary (the results' columns)
    goal: Goal | None

    def trials(self) -> list[Trial]:
        """Every case × parameter set × seed, with stable ids (``case-p003-s1``)."""
        out = []
        for case, (i, params), seed in itertools.product(
            self.cases, enumerate(self.param_sets), self.seeds
        ):
            out.append(Trial(f"{case.name}-p{i:03d}-s{seed}", case, i, params, seed))
        return out


def _path(spec_dir: Path, value: Any, key: str) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(key, f"must be a path, got {value!r}")
    p = Path(value).expanduser()
    if p.is_absolute():
        found = p
    else:
        found = spec_dir / p
        if not found.exists():
            found = datasets_root() / p
    if not found.exists():
        raise ConfigError(
            key, f"{value}: no such file or folder (beside the spec, or in the datasets)"
        )
    return found.resolve()


def _case(spec_dir: Path, raw: Any, i: int) -> Case:
    where = f"case[{i}]"
    if not isinstance(raw, Mapping):
        raise ConfigError(where, "must be a table")
    kind = "slam" if "log" in raw else "visual"
    for key in raw:
        if key not in CASE_KEYS[kind]:
            raise ConfigError(
                f"{where}.{key}",
                f"unknown key of a {kind} case (known: {', '.join(CASE_KEYS[kind])})",
            )
    name = raw.get("name")
    if not isinstance(name, str) or not name or any(c in name for c in "/\\ \t"):
        raise ConfigError(
            f"{where}.name", f"must be a name without spaces or slashes, got {name!r}"
        )
    if kind == "slam":
        noise = raw.get("odometry_noise")
        if noise is not None and (
            not isinstance(noise, list)
            or len(noise) != 2
            or not all(isinstance(v, int | float) and v >= 0 for v in noise)
        ):
            raise ConfigError(
                f"{where}.odometry_noise", f"must be [sigma_xy_m, sigma_yaw_rad] ≥ 0, got {noise!r}"
            )
        max_scans = raw.get("max_scans")
        if max_scans is not None and (
            not isinstance(max_scans, int) or isinstance(max_scans, bool) or max_scans < 1
        ):
            raise ConfigError(f"{where}.max_scans", f"must be an integer ≥ 1, got {max_scans!r}")
        return Case(
            name, kind, log=_path(spec_dir, raw.get("log"), f"{where}.log"),
            odometry_noise=None if noise is None else (float(noise[0]), float(noise[1])),
            max_scans=max_scans,
        )  # fmt: skip
    if ("map_source" in raw) == ("map_dir" in raw):
        raise ConfigError(
            where, "needs exactly one of map_source (a drive to map) and map_dir (a map)"
        )
    map_cfg = raw.get("map", {})
    if not isinstance(map_cfg, Mapping):
        raise ConfigError(f"{where}.map", "must be a table of MapBuildConfig fields")
    try:
        apply_mapping(MapBuildConfig(), map_cfg, prefix=f"{where}.map.").validate()
    except ConfigError:
        raise
    truth = raw.get("truth")
    if truth is not None and truth != "index":
        truth = str(_path(spec_dir, truth, f"{where}.truth"))
    tol = raw.get("tolerance")
    if tol is not None and (
        not isinstance(tol, int | float) or isinstance(tol, bool) or not tol > 0
    ):
        raise ConfigError(f"{where}.tolerance", f"must be a number > 0, got {tol!r}")
    return Case(
        name, kind,
        query=_path(spec_dir, raw.get("query"), f"{where}.query"),
        map_source=_path(spec_dir, raw["map_source"], f"{where}.map_source") if "map_source" in raw else None,
        map=dict(map_cfg),
        map_dir=_path(spec_dir, raw["map_dir"], f"{where}.map_dir") if "map_dir" in raw else None,
        truth=truth, tolerance=None if tol is None else float(tol),
    )  # fmt: skip


def config_for(case: Case, base: Mapping[str, Any], params: Mapping[str, Any]) -> Any:
    """The configuration of a trial of ``case``: the kind's defaults, ``base``, ``params``."""
    default: Any = SlamConfig() if case.kind == "slam" else LocalizeConfig()
    cfg = apply_mapping(apply_mapping(default, base), params)
    if case.kind == "visual":
        cfg.validate()
    return cfg


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec file (see the module docstring); nothing runs."""
    p = Path(path)
    return parse_spec(read_table(p), p.parent.resolve(), p.resolve())


def parse_spec(raw: Mapping[str, Any], spec_dir: Path, path: Path | None = None) -> SweepSpec:
    """Check a sweep spec already read into a table (TOML or JSON); relative paths are
    looked up in ``spec_dir``, then in the datasets. ``path``: the spec's file, if any."""
    if not isinstance(raw, Mapping):
        raise ConfigError("spec", "must be a table (object) of the sweep's keys")
    for key in raw:
        if key not in TOP_KEYS:
            raise ConfigError(key, f"unknown key of a sweep spec (known: {', '.join(TOP_KEYS)})")
    seeds = raw.get("seeds", [0])
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**63 for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise ConfigError("seeds", f"must be a list of distinct integers ≥ 0, got {seeds!r}")
    cases_raw = raw.get("case")
    if not isinstance(cases_raw, list) or not cases_raw:
        raise ConfigError("case", "a sweep needs at least one [[case]]")
    cases = [_case(spec_dir, c, i) for i, c in enumerate(cases_raw)]
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ConfigError("case", f"case names must be distinct, got {names}")
    base = raw.get("base", {})
    if not isinstance(base, Mapping):
        raise ConfigError("base", "must be a table of parameters")
    if "grid" in raw and "variant" in raw:
        raise ConfigError("grid", "give [grid] or [[variant]] tables, not both")
    if "variant" in raw:
        variants = raw["variant"]
        if (
            not isinstance(variants, list)
            or not variants
            or not all(isinstance(v, Mapping) for v in variants)
        ):
            raise ConfigError("variant", "must be a list of parameter tables")
        param_sets = [{k: _leaf(v, k) for k, v in _dotted(dict(var)).items()} for var in variants]
    else:
        grid = raw.get("grid", {})
        if not isinstance(grid, Mapping):
            raise ConfigError("grid", "must be a table of parameter lists")
        dotted = _dotted(dict(grid))
        for key, values in dotted.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(
                    f"grid.{key}", f"must be a non-empty list of values, got {values!r}"
                )
        if "grid" in raw and not dotted:
            raise ConfigError("grid", "is empty (leave [grid] out to run the defaults only)")
        keys_g = list(dotted)
        param_sets = [
            dict(zip(keys_g, combo, strict=True)) for combo in itertools.product(*dotted.values())
        ]
    keys = sorted({k for ps in param_sets for k in ps})
    for case in cases:  # every parameter set must fit every case's configuration
        for ps in param_sets:
            try:
                config_for(case, base, ps)
            except ConfigError as exc:
                raise ConfigError(exc.field, f"{exc.reason} (case {case.name})") from None
    goal = None
    if "goal" in raw:
        g = raw["goal"]
        if not isinstance(g, Mapping) or not isinstance(g.get("metric"), str):
            raise ConfigError("goal.metric", "a goal names a metric of metrics.json")
        for key in g:
            if key not in ("metric", "at_least", "at_most"):
                raise ConfigError(f"goal.{key}", "unknown key (known: metric, at_least, at_most)")
        if ("at_least" in g) == ("at_most" in g):
            raise ConfigError("goal", "needs exactly one of at_least and at_most")
        bound = "at_least" if "at_least" in g else "at_most"
        if not isinstance(g[bound], int | float) or isinstance(g[bound], bool):
            raise ConfigError(f"goal.{bound}", f"must be a number, got {g[bound]!r}")
        goal = Goal(str(g["metric"]), g.get("at_least"), g.get("at_most"))
    where = path if path is not None else spec_dir
    return SweepSpec(where, seeds, cases, dict(base), param_sets, keys, goal)


def _dotted(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, Mapping):
            out.update(_dotted(dict(v), f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _leaf(value: Any, key: str) -> Any:
    if isinstance(value, list | Mapping):
        raise ConfigError(f"variant.{key}", f"must be one value, got {value!r}")
    return value


def case_json(case: Case) -> dict[str, Any]:
    """A case as JSON (paths as strings) for a trial's task."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(case).items()}
