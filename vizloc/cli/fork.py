"""``vizloc fork``: a run that shares a run's steps up to step K and goes on with other
parameters (glue only; :mod:`vizloc.run.fork`).

    vizloc fork RUN_DIR --step K [--config FILE.toml] [--set KEY=VALUE ...] -o NEW_RUN

``--config`` is a TOML file nested like the run's configuration (a visual run's
``LocalizeConfig``: ``[filter] likelihood_lambda = 0.3``; a SLAM run's ``SlamConfig``);
``--set filter.likelihood_lambda=0.3`` sets one parameter by its dotted name (a TOML value;
anything else is a string) over the file. With neither, the fork is its parent again.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from typing import Any

from vizloc.configs import nested, read_table
from vizloc.errors import ConfigError


def read_params(config: str | None, sets: list[str]) -> dict[str, Any]:
    """The parameters of ``--config FILE`` with every ``--set KEY=VALUE`` over them."""
    params: dict[str, Any] = {} if config is None else read_table(config)
    for item in sets:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError("--set", f"expected KEY=VALUE, got {item!r}")
        try:
            value: Any = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        params = nested({**_dotted(params), key.strip(): value})
    return params


def _dotted(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        out.update(_dotted(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def run(args: argparse.Namespace) -> int:
    from vizloc.run.fork import fork_in_folder

    params = read_params(args.config, args.set)
    metrics = fork_in_folder(args.run_dir, args.step, params, args.output)
    print(json.dumps(metrics, indent=1, sort_keys=True, default=str))
    print(f"fork: {args.run_dir} at step {args.step} -> {args.output}", file=sys.stderr)
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``fork`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser(
        "fork", help="a run sharing a run's steps up to step K, then other parameters"
    )
    p.add_argument("run_dir", help="the parent run folder (of localize, slam or fork -o)")
    p.add_argument("--step", type=int, required=True, help="the last step shared with it")
    p.add_argument("--config", help="TOML file of parameters, nested like the run's config")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one parameter by its dotted name (repeatable), e.g. filter.likelihood_lambda=0.3",
    )
    p.add_argument("-o", "--output", required=True, help="the fork's run folder")
    p.set_defaults(func=run)
