"""Synthetic driving world written in NAVSIM's real on-disk formats.

`generate(out, num_logs=..., seed=...)` writes an OPENSCENE_DATA_ROOT (`out/openscene`), a
NUPLAN_MAPS_ROOT (`out/maps`) and split files (`out/splits`); the command line is
`python -m drivefuture_jax.data.synthetic --out DIR --logs N --seed S`. Modules: `world` (road
network, signals, map layers), `traffic` (road users and the ego driver), `render` (cameras),
`lidar` (merged point clouds, `.pcd`), `writers` (GPKG, pickles, YAML), `scenarios` (staged
families of events that reward foresight, `--scenarios`, and their per-token labels),
`violations` (families in which the recorded human breaks a rule of the PDM score,
`--scenarios human_violations`) and `generator` (the whole pipeline).
"""

from drivefuture_jax.data.synthetic.generator import (
  HARD,
  TEST,
  TRAIN,
  TWO_STAGE,
  generate,
  plan_logs,
  write_log,
)
from drivefuture_jax.data.synthetic.world import LOCATIONS, build_world

__all__ = [
  "HARD",
  "LOCATIONS",
  "TEST",
  "TRAIN",
  "TWO_STAGE",
  "build_world",
  "generate",
  "plan_logs",
  "write_log",
]
