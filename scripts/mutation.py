"""Mutation testing of the core modules with mutmut, each against the fast tests that cover it.

    python scripts/mutation.py                      # every module below, one after the other
    python scripts/mutation.py vizloc/pf.py         # one module
    python scripts/mutation.py --keep DIR app/auth.py   # keep the tree: `cd DIR && mutmut show NAME`

Each module is mutated in a copy of the checked-in tree (a temporary folder, or ``--keep``),
with mutmut's configuration written into the copy's ``pyproject.toml``: ``only_mutate`` the
module, ``pytest_add_cli_args_test_selection`` its tests. One worker (``--max-children 1``):
the machine is shared. Prints, per module, the mutants, killed, surviving and timed-out counts
and the names of the survivors (see them with ``mutmut show NAME`` in the kept tree).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# module -> the tests that cover it and run in seconds (slow end-to-end tests are left out)
MODULES: dict[str, list[str]] = {
    "vizloc/pf.py": ["tests/test_pf.py", "tests/test_route_filter_mechanics.py"],
    "vizloc/route/observation.py": [
        "tests/test_observation.py",
        "tests/test_route_filter.py",
        "tests/test_route_filter_mechanics.py",
    ],
    "vizloc/route/filter.py": [
        "tests/test_route_filter.py",
        "tests/test_route_filter_mechanics.py",
    ],
    "vizloc/run/store.py": ["tests/test_store.py"],
    "vizloc/run/checkpoint.py": [
        "tests/test_checkpoint.py",
        "-k",
        "round_trips or damaged or fingerprint or ahead or truncate",
    ],
    "vizloc/run/driver.py": [
        "tests/test_slam_resume.py",
        "-k",
        "cut_by_its_gate or restores_the_whole",
    ],
    "app/auth.py": ["tests/test_app_auth.py"],
}


def _copy_tree(dest: Path) -> None:
    files = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file() and not name.startswith(("docs/", "bench/")):
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def _configure(tree: Path, module: str, tests: list[str]) -> None:
    config = (
        "\n[tool.mutmut]\n"
        'source_paths = ["vizloc", "app"]\n'
        f"only_mutate = [{json.dumps(module)}]\n"
        'also_copy = ["static"]\n'
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]\n'
    )
    with (tree / "pyproject.toml").open("a", encoding="utf-8") as fh:
        fh.write(config)


def _results(tree: Path) -> dict[str, list[str]]:
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=tree,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    by_status: dict[str, list[str]] = {}
    for line in out.splitlines():
        if ":" in line:
            name, status = line.rsplit(":", 1)
            by_status.setdefault(status.strip(), []).append(name.strip())
    return by_status


def mutate(module: str, tree: Path) -> dict[str, list[str]]:
    tree.mkdir(parents=True, exist_ok=True)
    _copy_tree(tree)
    _configure(tree, module, MODULES[module])
    started = time.monotonic()
    subprocess.run(
        [sys.executable, "-m", "mutmut", "run", "--max-children", "1"],
        cwd=tree,
        check=False,
        stdout=subprocess.DEVNULL,
    )
    res = _results(tree)
    total = sum(len(v) for v in res.values())
    counts = ", ".join(f"{k} {len(v)}" for k, v in sorted(res.items()))
    print(f"{module}: {total} mutants: {counts} ({time.monotonic() - started:.0f} s)", flush=True)
    for name in res.get("survived", []) + res.get("timeout", []) + res.get("no tests", []):
        print(f"  {name}", flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", default=list(MODULES), choices=[*MODULES, []])
    ap.add_argument("--keep", type=Path, help="mutate in this folder and keep it")
    args = ap.parse_args()
    for module in args.modules:
        if args.keep is not None:
            mutate(module, args.keep / module.replace("/", "_"))
        else:
            with tempfile.TemporaryDirectory(prefix="vizloc-mutation-") as tmp:
                mutate(module, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
