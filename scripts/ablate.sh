#!/usr/bin/env bash
# The ablation table of the scenario world: full DriveFuture vs no world model vs PFG off,
# 2 seeds, 30 epochs, on a synthetic world with the five scenario families where foresight should
# pay (20 logs: every family in synthetic_test), one-stage (synthetic_test, with a by-family
# table) and two-stage (synthetic_hard_two_stage) EPDMS with 95 % intervals; then the mechanism
# diagnostics of the full model. About 50 minutes on 2 CPU cores; rerun the same command to
# resume.
#   bash scripts/ablate.sh [OUT] [extra --config.a.b=value overrides]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/ablate}
shift || true
WORLD=runs/scenario_world
if [ ! -d "$WORLD/openscene/navsim_logs" ]; then
  .venv/bin/python -m drivefuture_jax.data.synthetic --out "$WORLD" --logs 20 --seed 0 \
    --scenarios all,default --workers 2
fi
export OPENSCENE_DATA_ROOT="$WORLD/openscene" NUPLAN_MAPS_ROOT="$WORLD/maps" NAVSIM_EXP_ROOT="$WORLD/exp"
.venv/bin/python -m drivefuture_jax.runs.ablate --config configs/demo.py --rows full,no_wm,no_pfg \
  --seeds 2 --splits synthetic_test,synthetic_hard_two_stage --out "$OUT" --workers 1 \
  --config.train.epochs=30 "$@"
for seed in 0 1; do
  .venv/bin/python -m drivefuture_jax.runs.diagnose --workdir "$OUT/train/base/seed$seed" \
    --split synthetic_test --out "$OUT/diagnostics/seed$seed" --max-tokens 0
done
