"""Mutation testing of the core modules with mutmut, each against the fast tests that cover it.

    python scripts/mutation.py                      # every module below, one after the other
    python scripts/mutation.py vizloc/pf.py         # one module
    python scripts/mutation.py --keep DIR app/auth.py   # keep the tree: `cd DIR && mutmut show NAME`
    python scripts/mutation.py --sample 2 vizloc/route/filter.py  # the mutants numbered *0, *1
    python scripts/mutation.py --keep DIR --report   # the counts of the trees kept in DIR again

Each module is mutated in a copy of the checked-in tree (a temporary folder, or ``--keep``),
with mutmut's configuration written into the copy's ``pyproject.toml``: ``only_mutate`` the
module, ``pytest_add_cli_args_test_selection`` its tests. One worker (``--max-children 1``):
the machine is shared. ``--sample K`` runs only the mutants whose number ends in a digit below
K (about K tenths of them, spread over every function); the others count as "not checked".

Prints, per module, the mutants, killed, equivalent (the survivors listed with the reason in
``scripts/mutation_equivalent.toml``, each read by hand), surviving (the others: a test is
missing) and the counts of the other mutmut states, then the names of the surviving mutants
(see them with ``mutmut show NAME`` in the kept tree) and of listed equivalents that no longer
survive (the list is stale: the module changed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EQUIVALENT = Path(__file__).with_name("mutation_equivalent.toml")

# module -> the tests that cover it and run in seconds (slow end-to-end tests are left out)
MODULES: dict[str, list[str]] = {
    "vizloc/pf.py": ["tests/test_pf.py", "tests/test_route_filter_mechanics.py"],
    "vizloc/route/observation.py": [
        "tests/test_observation.py",
        "tests/test_route_filter.py",
        "tests/test_route_filter_mechanics.py",
    ],
    # the mechanics and the units (4 s): the behaviour tests of test_route_filter.py take 15 s a
    # mutant
    "vizloc/route/filter.py": [
        "tests/test_route_filter_units.py",
        "tests/test_route_filter_mechanics.py",
    ],
    "vizloc/route/estimate.py": [
        "tests/test_route_filter_units.py",
        "tests/test_route_filter_mechanics.py",
    ],
    "vizloc/route/stops.py": ["tests/test_stops_units.py"],
    "vizloc/run/store.py": ["tests/test_store.py"],
    "vizloc/run/checkpoint.py": ["tests/test_checkpoint.py"],
    "vizloc/run/driver.py": [
        "tests/test_run_driver.py",
        "tests/test_slam_resume.py::test_a_slam_run_cut_by_its_gate_resumes_to_the_uninterrupted_records",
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


def equivalent_mutants(module: str) -> dict[str, str]:
    """The mutants of ``module`` read and found equivalent: name -> why."""
    with EQUIVALENT.open("rb") as fh:
        listed: dict[str, dict[str, str]] = tomllib.load(fh)
    return dict(listed.get(module, {}))


def summary(module: str, res: dict[str, list[str]], seconds: float | None) -> list[str]:
    """The lines printed for one module (see the module docstring)."""
    equivalent = equivalent_mutants(module)
    survived = res.get("survived", [])
    counts = {
        "killed": len(res.get("killed", [])),
        "equivalent": sum(name in equivalent for name in survived),
        "surviving": sum(name not in equivalent for name in survived),
    }
    counts.update({k: len(v) for k, v in sorted(res.items()) if k not in ("killed", "survived")})
    total = sum(len(v) for v in res.values())
    text = ", ".join(f"{k} {v}" for k, v in counts.items())
    took = "a kept tree's results" if seconds is None else f"{seconds:.0f} s"
    lines = [f"{module}: {total} mutants: {text} ({took})"]
    lines += [f"  surviving: {n}" for n in survived if n not in equivalent]
    lines += [f"  {status}: {n}" for status in ("timeout", "no tests") for n in res.get(status, [])]
    checked = set(res.get("killed", [])) | set(res.get("timeout", []))
    lines += [f"  listed as equivalent but killed: {n}" for n in sorted(equivalent) if n in checked]
    known = {n for names in res.values() for n in names}
    lines += [
        f"  listed as equivalent, no such mutant: {n}" for n in sorted(set(equivalent) - known)
    ]
    return lines


def mutate(module: str, tree: Path, sample: int | None = None) -> dict[str, list[str]]:
    tree.mkdir(parents=True, exist_ok=True)
    _copy_tree(tree)
    _configure(tree, module, MODULES[module])
    started = time.monotonic()
    names = [] if sample is None else [f"*__mutmut_*[0-{sample - 1}]"]
    subprocess.run(
        [sys.executable, "-m", "mutmut", "run", "--max-children", "1", *names],
        cwd=tree,
        check=False,
        stdout=subprocess.DEVNULL,
    )
    res = _results(tree)
    for line in summary(module, res, time.monotonic() - started):
        print(line, flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", default=list(MODULES), choices=[*MODULES, []])
    ap.add_argument("--keep", type=Path, help="mutate in this folder and keep it")
    ap.add_argument(
        "--sample",
        type=int,
        choices=range(1, 10),
        metavar="K",
        help="only the mutants whose number ends in a digit below K (about K tenths)",
    )
    ap.add_argument(
        "--report",
        action="store_true",
        help="with --keep: print the counts of the trees kept there again, running nothing",
    )
    args = ap.parse_args()
    if args.report:
        if args.keep is None:
            ap.error("--report reads the trees of --keep DIR")
        for module in args.modules:
            res = _results(args.keep / module.replace("/", "_"))
            for line in summary(module, res, None):
                print(line, flush=True)
        return 0
    for module in args.modules:
        if args.keep is not None:
            mutate(module, args.keep / module.replace("/", "_"), args.sample)
        else:
            with tempfile.TemporaryDirectory(prefix="vizloc-mutation-") as tmp:
                mutate(module, Path(tmp), args.sample)
    return 0


if __name__ == "__main__":
    sys.exit(main())
