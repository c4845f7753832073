"""The layers of DESIGN.md: the library never imports the web stack."""

import subprocess
import sys


def test_importing_every_library_module_loads_no_web_framework():
    code = (
        "import importlib, pkgutil, sys, vizloc\n"
        "for m in pkgutil.walk_packages(vizloc.__path__, 'vizloc.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(n for n in ('fastapi', 'starlette', 'uvicorn', 'viser') if n in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def _imports(root: str) -> dict[str, set[str]]:
    """Module name → the project modules it imports (every ``import`` / ``from … import``
    statement of ``root``'s files, at any depth, lazy ones included)."""
    import ast
    from pathlib import Path

    base = Path(__file__).resolve().parent.parent
    graph: dict[str, set[str]] = {}
    for path in sorted((base / root).rglob("*.py")):
        rel = path.relative_to(base).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
        graph[name] = {m for m in found if m.split(".")[0] in ("vizloc", "app")}
    return graph


def test_no_library_module_imports_the_web_layer():
    graph = _imports("vizloc")
    assert len(graph) > 40
    bad = sorted(
        f"{m} -> {d}" for m, deps in graph.items() for d in deps if d.split(".")[0] == "app"
    )
    assert bad == []


def test_the_web_layer_imports_the_library_and_never_the_other_way():
    graph = _imports("app")
    assert any(d.startswith("vizloc.run.") for deps in graph.values() for d in deps)


def test_no_import_cycle_between_project_modules():
    graph = {**_imports("vizloc"), **_imports("app")}
    modules = set(graph)
    edges = {m: {d for d in deps if d in modules and d != m} for m, deps in graph.items()}
    # a package's __init__ that only re-exports is not an edge of its own submodules' cycle
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m: str, path: list[str]) -> bool:
        state[m] = 1
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                cycle.extend([*path[path.index(d) :], d] if d in path else [m, d])
                return True
            if state.get(d) is None and visit(d, [*path, d]):
                return True
        state[m] = 2
        return False

    for m in sorted(edges):
        if state.get(m) is None and visit(m, [m]):
            break
    assert cycle == [], " -> ".join(cycle)


def test_no_module_is_over_500_lines():
    from pathlib import Path

    base = Path(__file__).resolve().parent.parent
    long = {
        str(p.relative_to(base)): n
        for root in ("vizloc", "app")
        for p in (base / root).rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > 500
    }
    assert long == {}
