#!/usr/bin/env bash
# Sets everything up and runs the main job: the dashboard on a ready demo (a drive vizloc
# generates itself, its map, a finished run and a run computing live). Open the printed URL.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/vizloc demo --serve "$@"
