#!/usr/bin/env bash
# The ablation table of the demo world: full DriveFuture vs no world model vs PFG off, 3 seeds,
# one-stage (synthetic_test) and two-stage (synthetic_hard_two_stage) EPDMS with 95 % intervals.
# About an hour on 2 CPU cores at the default 60 epochs; rerun the same command to resume.
#   bash scripts/ablate.sh [OUT] [extra --config.a.b=value overrides]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/ablate}
shift || true
WORLD=runs/demo/world
if [ ! -d "$WORLD/openscene/navsim_logs" ]; then
  .venv/bin/python -m drivefuture_jax.data.synthetic --out "$WORLD" --logs 8 --seed 0 --workers 2
fi
export OPENSCENE_DATA_ROOT="$WORLD/openscene" NUPLAN_MAPS_ROOT="$WORLD/maps" NAVSIM_EXP_ROOT="$WORLD/exp"
.venv/bin/python -m drivefuture_jax.runs.ablate --config configs/demo.py --rows demo --seeds 3 \
  --splits synthetic_test,synthetic_hard_two_stage --out "$OUT" --workers 2 "$@"
