#!/usr/bin/env bash
# Create (or refresh) the project-local virtual environment .venv from pyproject.toml.
# The venv is isolated from anything installed by hand on the machine (no system site-packages),
# and is rebuilt whenever pyproject.toml changes, so a missing dependency cannot hide.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp_want=$(sha256sum pyproject.toml | cut -d' ' -f1)
stamp_file=.venv/.agrinav-deps
if [ -x .venv/bin/python ] && [ -f "$stamp_file" ] && [ "$(cat "$stamp_file")" = "$stamp_want" ]; then
  # dependencies unchanged: only make sure the package itself is (editable-)installed
  .venv/bin/python -c "import agrinav" 2>/dev/null && exit 0
fi
echo "[bootstrap] building .venv from pyproject.toml (first run takes a few minutes)" >&2
rm -rf .venv
"$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" >&2 || true
# torch/torchvision first, pinned (taken from the local package mirror where one is configured)
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1" 2>&1 | grep -v "is ignored" >&2 || true
.venv/bin/python -m pip install -q -e ".[test]" 2>&1 | grep -v "is ignored" >&2 || true
.venv/bin/python -c "import agrinav, torch, torchvision, numpy, scipy, matplotlib, yaml, pycocotools, rosbags, cyclonedds" \
  || { echo "[bootstrap] dependency installation failed" >&2; exit 1; }
echo "$stamp_want" > "$stamp_file"
echo "[bootstrap] .venv ready" >&2
