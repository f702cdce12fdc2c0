#!/usr/bin/env bash
# The core at its declared minimum versions: a separate environment (.venv-floors) resolved
# by uv with --resolution lowest-direct (every direct dependency at the lowest version that
# pyproject.toml allows), then the tests of the core. torch is held at the local CPU build
# (2.13.0): the lowest torch on PyPI pulls a multi-GB CUDA build, so torch's floor is not
# tested here and docs/getting-started.md says so.
#   bash scripts/test_floors.sh            resolve, install, test
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test >/dev/null   # uv comes with the dev extra
UV=.venv/bin/uv
"$UV" venv --quiet --clear --python "${PYTHON:-python3}" .venv-floors
echo "torch==2.13.0" > .venv-floors/overrides.txt
"$UV" pip install --quiet --python .venv-floors/bin/python --resolution lowest-direct \
    --find-links /opt/wheels --override .venv-floors/overrides.txt \
    -e ".[dev]" "pytest>=8" "hypothesis>=6.100"
.venv-floors/bin/python -m pip --version >/dev/null 2>&1 || true
"$UV" pip list --quiet --python .venv-floors/bin/python 2>/dev/null \
    | grep -Ei '^(torch|numpy|scipy|gymnasium|matplotlib|rich|numba) ' || true
exec .venv-floors/bin/python -m pytest -p no:cacheprovider -n auto --dist loadfile \
    tests/distributional tests/sketches tests/lsvi tests/ch4 tests/seeds/test_streams.py \
    tests/seeds/test_finite_seeds.py tests/envs/test_nchain.py tests/envs/test_finite.py \
    tests/envs/test_maxent.py tests/preference/test_losses.py tests/preference/test_tabular.py \
    tests/preference/test_data.py tests/test_cli.py "$@"
