#!/usr/bin/env bash
# Set everything up, then run the whole test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export AGRINAV_DATA_DIR="${AGRINAV_DATA_DIR:-$(cd .. && pwd)/shared/data}"
[ -d "$AGRINAV_DATA_DIR" ] || echo "[test] AGRINAV_DATA_DIR=$AGRINAV_DATA_DIR does not exist: real-data tests will skip" >&2
export MPLBACKEND=Agg
exec .venv/bin/python -m pytest -n 2 -q "$@"
