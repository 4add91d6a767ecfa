#!/usr/bin/env bash
# Set everything up, then run the main job: the closed-loop spec scenario and its report.
# Extra arguments go to `agrinav sim` (e.g. --scenario curved --set seed=3 --out out/curved).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
if [ "$#" -eq 0 ]; then set -- --out out/spec; fi
exec .venv/bin/agrinav sim "$@"
