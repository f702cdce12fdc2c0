#!/usr/bin/env bash
# The main job: the N-Chain study (Table 3.1, Fig. 3.5, Fig. 3.6) at its quick preset.
# It needs only the core install (no test extra).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/distalign reproduce nchain --preset quick --out "${1:-runs/nchain-quick}"
