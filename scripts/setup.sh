#!/usr/bin/env bash
# Create .venv when missing and install distalign with its test extra.
# torch: the CPU build 2.13.0 is installed first when no torch is present (an unpinned torch
# would pull a multi-GB CUDA build); pyproject.toml keeps a range that it satisfies.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/pip install --quiet "torch==2.13.0"
fi
if ! .venv/bin/python -c "import distalign, pytest, ruff, hypothesis" >/dev/null 2>&1 \
   || [ pyproject.toml -nt .venv/.distalign-installed ]; then
  .venv/bin/pip install --quiet -e ".[test]"
  touch .venv/.distalign-installed
fi
