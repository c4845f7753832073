#!/usr/bin/env bash
# Sets everything up and runs the main job: the demo on a drive vizloc generates itself.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/vizloc demo "$@"
