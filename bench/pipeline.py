"""Benchmark of the input pipeline: cache build and samples/s delivered, against the train step.

On a synthetic world (generated, or `--world DIR` from `python -m drivefuture_jax.data.synthetic`)
it builds the feature cache of synthetic_train at demo and at navtrain resolution (reporting
bytes/token and tokens/s), then times the grain pipeline (read, JPEG decode, batch, device_put)
and, at the same image and BEV sizes, one jitted loss + gradient step of the demo-width model
(the rate at which training consumes samples). Run:

`python bench/pipeline.py [--world DIR] [--workers N] [--batches N]`

The last line reads `pipeline: <samples/s> samples/s` (demo resolution).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivefuture_jax.data import cache as feature_cache  # noqa: E402
from drivefuture_jax.data import pipeline  # noqa: E402
from drivefuture_jax.data.paths import NavsimPaths  # noqa: E402
from drivefuture_jax.runs import build  # noqa: E402
from drivefuture_jax.runs.configs import load_config  # noqa: E402

SPLIT = "synthetic_train"


def pipeline_rate(cache, batch_size: int, batches: int, workers: int, prefetch: int) -> float:
  """Samples/s of the training iterator after two warm-up batches."""
  it = pipeline.train_iterator(
    cache, global_batch_size=batch_size, seed=0, num_workers=workers, prefetch=prefetch
  )
  try:
    for _ in range(2):
      jax.block_until_ready(next(it)["images"])
    start = time.perf_counter()
    for _ in range(batches):
      jax.block_until_ready(next(it)["images"])
    return batches * batch_size / (time.perf_counter() - start)
  finally:
    it.close()


def train_step_rate(config, batch_size: int, steps: int) -> float:
  """Samples/s of a jitted loss + gradient of the config's model on random inputs."""
  from flax import nnx

  from drivefuture_jax.diffusion.schedules import DDPMSchedule
  from drivefuture_jax.training.loss import Batch, drivefuture_loss

  m = config.model
  model = build.build_model(config)
  graphdef, params = nnx.split(model)
  schedule = DDPMSchedule(num_train_timesteps=config.diffusion.num_train_timesteps)
  cfg = build.loss_config(config)

  def loss(params, batch, key):
    return drivefuture_loss(
      nnx.merge(graphdef, params), batch, key, alpha=0.5, schedule=schedule, cfg=cfg
    )[0]

  step = jax.jit(jax.value_and_grad(loss))
  rng = np.random.default_rng(0)
  h, w = m.image_size
  b = batch_size
  batch = Batch(
    images=rng.integers(0, 256, (b, 2, 2, h, w, 3), dtype=np.uint8),
    status=rng.normal(size=(b, 8)).astype(np.float32),
    ego_motion=rng.normal(size=(b, 4)).astype(np.float32),
    trajectory=np.cumsum(rng.uniform(0, 2, (b, m.horizon, 3)), 1).astype(np.float32),
    bev_labels=rng.integers(0, m.bev_classes, (b, *m.bev_size)).astype(np.int32),
    future_images=rng.integers(0, 256, (b, 2, h, w, 3), dtype=np.uint8),
    has_future=np.ones((b,), bool),
  )
  key = jax.random.key(0)
  jax.block_until_ready(step(params, batch, key))
  start = time.perf_counter()
  for _ in range(steps):
    jax.block_until_ready(step(params, batch, key))
  return steps * b / (time.perf_counter() - start)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("--world", type=pathlib.Path, default=None, help="existing synthetic world")
  parser.add_argument("--logs", type=int, default=3, help="logs of a generated world")
  parser.add_argument("--frames-per-log", type=int, default=24)
  parser.add_argument("--image-size", default="480x270", help="camera WIDTHxHEIGHT if generated")
  parser.add_argument("--workers", type=int, default=0, help="grain worker processes")
  parser.add_argument("--cache-workers", type=int, default=2)
  parser.add_argument("--prefetch", type=int, default=2)
  parser.add_argument("--batches", type=int, default=5)
  parser.add_argument("--steps", type=int, default=2)
  parser.add_argument("--skip-navtrain-step", action="store_true", help="no navtrain-size step")
  args = parser.parse_args()

  tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
  world = args.world
  if world is None:
    from drivefuture_jax.data.synthetic import generate

    width, height = (int(v) for v in args.image_size.split("x"))
    world = tmp / "world"
    summary = generate(
      world,
      num_logs=args.logs,
      seed=0,
      image_size=(width, height),
      frames_per_log=args.frames_per_log,
      num_hard_logs=0,
      workers=args.cache_workers,
    )
    print(f"world: {summary['frames']} frames at {width}x{height} in {summary['seconds']} s")
  paths = NavsimPaths.of_world(world, tmp)
  demo = load_config(ROOT / "configs" / "demo.py")
  navtrain_size = load_config(
    ROOT / "configs" / "demo.py",
    ["model.image_size=(512, 2048)", "model.bev_size=(128, 256)", "data.bev_pixel_size=0.25"],
  )
  batch_sizes = {"demo": demo.train.batch_size, "navtrain": 16}
  rates = {}
  for name, config in (("demo", demo), ("navtrain", navtrain_size)):
    settings = build.feature_settings(config)
    report = feature_cache.build_cache(
      SPLIT, settings, tmp / f"cache_{name}", args.cache_workers, paths=paths, progress=False
    )
    print(
      f"{name} {settings.image_size[1]}x{settings.image_size[0]}: cache {report.built} tokens, "
      f"{report.tokens_per_s:.2f} tokens/s with {args.cache_workers} workers, "
      f"{report.bytes_per_token / 1024:.1f} KiB/token"
    )
    cache = feature_cache.FeatureCache(tmp / f"cache_{name}", SPLIT)
    b = min(batch_sizes[name], len(cache))
    rate = pipeline_rate(cache, b, args.batches, args.workers, args.prefetch)
    rates[name] = rate
    line = f"{name}: pipeline {rate:.1f} samples/s (batch {b}, {args.workers} workers)"
    if name == "demo" or not args.skip_navtrain_step:
      step = train_step_rate(config, min(b, 8 if name == "demo" else 2), args.steps)
      line += f"; demo-width train step {step:.1f} samples/s on {jax.devices()[0].platform}"
    print(line, flush=True)
  print(f"pipeline: {rates['demo']:.1f} samples/s")


if __name__ == "__main__":
  main()
