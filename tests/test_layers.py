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
