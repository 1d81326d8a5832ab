"""Benchmark of the scorer's target generation: vocabulary trajectories scored per second.

Generates a small synthetic world, builds the metric caches of its training split (not timed),
then times `scorer.targets.build_targets` (PDM sub-scores of every vocabulary entry in every
scene, shards written) and extrapolates to navtrain (103,288 scenes) with a 16,384-entry
vocabulary. Run `python bench/targets.py [--vocab-size V] [--scenes S] [--workers N]
[--chunk C]`; the last line is

`targets: <x> trajectories/s, <h> h for navtrain at 16384`

with the rate of `--workers` processes on this machine (GTRS's pickle took Hydra-MDP users
3 days on 112 cores for 4,096 entries).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
NAVTRAIN_SCENES = 103_288
"""navtrain's scenes (docs/navsim-spec.md: 1,192 logs, 103,288 scenes)."""
NAVTRAIN_VOCAB = 16_384
RESULT = "targets: {:.0f} trajectories/s, {:.1f} h for navtrain at 16384"


def arc_vocabulary(size: int, seed: int = 0):
  """`size` constant-speed, constant-curvature trajectories (speeds -2..16 m/s)."""
  from drivefuture_jax.scorer.select import interpolate_to_10hz
  from drivefuture_jax.scorer.vocab import Vocabulary

  rng = np.random.default_rng(seed)
  t = np.arange(1, 9) * 0.5
  speed = rng.uniform(-2, 16, (size, 1))
  curvature = rng.uniform(-0.2, 0.2, (size, 1))
  s = speed * t
  heading = curvature * s
  x = np.sin(heading) / curvature
  y = (1 - np.cos(heading)) / curvature
  knots = np.stack([x, y, heading], -1)
  return Vocabulary(poses=interpolate_to_10hz(knots), split="bench", seed=seed, num_source=size)


def measure(vocab_size: int, scenes: int, workers: int, chunk: int, root: Path) -> float:
  """Trajectories per second of `build_targets` on `scenes` scenes of a generated world."""
  from drivefuture_jax.data.paths import NavsimPaths
  from drivefuture_jax.data.splits import resolve_split
  from drivefuture_jax.data.synthetic import generate
  from drivefuture_jax.metrics.pdm import split_caches
  from drivefuture_jax.scorer import targets

  logs = max(2, -(-scenes // 12) + 1)
  generate(root, num_logs=logs, seed=3, image_size=(64, 36), frames_per_log=24, num_hard_logs=1)
  os.environ.update(
    OPENSCENE_DATA_ROOT=str(root / "openscene"),
    NUPLAN_MAPS_ROOT=str(root / "maps"),
    NAVSIM_EXP_ROOT=str(root / "exp"),
  )
  paths = NavsimPaths.from_env()
  split = resolve_split("synthetic_train", paths)
  loader = split.scene_loader(paths, sensors=False)
  tokens = loader.tokens[:scenes]
  split_caches.build_metric_caches(
    loader, version="v2", paths=paths, tokens=tokens, workers=workers, progress=False
  )
  vocab = arc_vocabulary(vocab_size)
  settings = targets.TargetSettings(chunk=chunk)
  # Warm-up on one scene (imports, first calls), outside the timing.
  targets.build_targets(
    split,
    vocab,
    targets_dir=root / "warm",
    settings=settings,
    paths=paths,
    tokens=tokens[:1],
    progress=False,
  )
  t0 = time.perf_counter()
  report = targets.build_targets(
    split,
    vocab,
    targets_dir=root / "targets",
    settings=settings,
    paths=paths,
    tokens=tokens,
    workers=workers,
    progress=False,
  )
  elapsed = time.perf_counter() - t0
  if report.failed:
    raise RuntimeError(f"targets failed: {report.failed}")
  print(
    f"{report.built} scenes x {vocab_size} trajectories in {elapsed:.1f} s "
    f"({workers} worker{'s' * (workers > 1)}, chunk {chunk}, {os.cpu_count()} CPUs)"
  )
  return report.built * vocab_size / elapsed


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--vocab-size", type=int, default=2048)
  p.add_argument("--scenes", type=int, default=6)
  p.add_argument("--workers", type=int, default=1)
  p.add_argument("--chunk", type=int, default=2048)
  a = p.parse_args(argv)
  sys.path.insert(0, str(REPO))
  with tempfile.TemporaryDirectory() as tmp:
    rate = measure(a.vocab_size, a.scenes, a.workers, a.chunk, Path(tmp))
  hours = NAVTRAIN_SCENES * NAVTRAIN_VOCAB / rate / 3600
  print(RESULT.format(rate, hours))
  return 0


if __name__ == "__main__":
  sys.exit(main())
