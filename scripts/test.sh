#!/usr/bin/env bash
# The test suite: lint, then pytest (the docs build, the code blocks of README.md and docs/,
# and the wheel are tested in tests/docs/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
.venv/bin/ruff check src tests benchmarks
exec .venv/bin/python -m pytest "$@"
