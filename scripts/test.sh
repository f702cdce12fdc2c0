#!/usr/bin/env bash
# The test suite: lint, then pytest (the docs build, the code blocks of README.md and docs/,
# and the wheel are tested in tests/docs/), one pytest-xdist worker per core, each test file
# on one worker (its module fixtures are built once). Extra arguments go to pytest, e.g.
# `bash scripts/test.sh -n 0 tests/label` for one directory in this process.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
.venv/bin/ruff check src tests benchmarks
exec .venv/bin/python -m pytest -n auto --dist loadfile "$@"
