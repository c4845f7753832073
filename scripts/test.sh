#!/usr/bin/env bash
# The whole test suite: lint, format check, type check, then every test (real data included).
# Real-data tests read the datasets folder: $VIZLOC_DATASETS or ../shared/data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Browser tests drive Debian's Chromium through Playwright (never `playwright install`).
if ! command -v chromium >/dev/null 2>&1; then
  echo "== installing Debian chromium for the browser tests"
  if [ "$(id -u)" -eq 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  fi
fi
echo "== ruff check"; .venv/bin/ruff check vizloc app tests bench
echo "== ruff format --check"; .venv/bin/ruff format --check vizloc app tests bench
echo "== mypy"; .venv/bin/mypy vizloc app
# The same floating-point kernels on every x86-64 machine: NumPy's AVX-512 exp/log/… round
# differently in the last bit from its AVX2 ones, and a particle filter amplifies that (on an
# AVX-512 machine vizloc eval's patch-sad and edge-ncc Nordland rows moved by up to 0.7
# points). The README's tables are produced with the same settings.
export NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"
export OPENBLAS_CORETYPE="${OPENBLAS_CORETYPE:-Haswell}"
echo "== pytest"
set +e
# FastAPI builds a route's parameters on its first request and silences pydantic's warning
# about their aliases with warnings.catch_warnings, which is not thread-safe: beside a test's
# own threads the silencing can be undone, and -W error turned it into an HTTP 500.
.venv/bin/python -m pytest -W error -W "ignore::pydantic.warnings.UnsupportedFieldAttributeWarning" \
  -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests"; exit 1; fi
exit "$rc"
