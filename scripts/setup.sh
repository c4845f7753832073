#!/usr/bin/env bash
# Creates .venv (if missing) and installs vizloc with its development tools into it.
# Idempotent and quick when nothing changed: the install is skipped while pyproject.toml and
# the Python are those of the last install (a stamp in .venv) and vizloc imports from here.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
STAMP=.venv/.vizloc-install-stamp
want="$(sha256sum pyproject.toml | cut -d' ' -f1) $(.venv/bin/python -c 'import sys; print(sys.version)' | head -n1)"
here="$(pwd)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] &&
  .venv/bin/python -c "import sys, vizloc, app; sys.exit(not vizloc.__file__.startswith('$here/'))" 2>/dev/null; then
  exit 0  # installed from this pyproject.toml already
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev]'
printf '%s\n' "$want" > "$STAMP"
