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
