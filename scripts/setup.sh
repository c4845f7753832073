#!/usr/bin/env bash
# Creates .venv (if missing) and installs vizloc with its development tools into it.
# Idempotent and quick when nothing changed: the install is skipped while pyproject.toml and
# constraints.txt and the Python are those of the last install (a stamp in .venv) and vizloc imports from here.
# Dependencies are installed at the versions of scripts/constraints.txt (the tested ones).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
STAMP=.venv/.vizloc-install-stamp
want="$(cat pyproject.toml scripts/constraints.txt | sha256sum | cut -d' ' -f1) $(.venv/bin/python -c 'import sys; print(sys.version)' | head -n1)"
here="$(pwd)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] &&
  .venv/bin/python -c "import sys, vizloc, app; sys.exit(not vizloc.__file__.startswith('$here/'))" 2>/dev/null; then
  exit 0  # installed from these files already
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -c scripts/constraints.txt -e '.[dev]'
printf '%s\n' "$want" > "$STAMP"
