"""Shared fixtures: the demo config shrunk further, so whole models compile in seconds on CPU."""

import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax.data.features import RASTER_CHANNELS
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.training.loss import Batch

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Tests build the same small programs many times (a model per test module, a train step per
# run); XLA's persistent cache turns every compile after the first into a disk read.
jax.config.update("jax_compilation_cache_dir", str(ROOT / ".jax_cache"))
# Entry points called in-process or as subprocesses enable the cache themselves: the same folder.
os.environ.setdefault("DRIVEFUTURE_JAX_CACHE", str(ROOT / ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


TINY_CONFIG = str(ROOT / "configs" / "demo.py") + ":tiny"
"""The test size of the demo config: whole models compile, train and sample in seconds."""


def tiny_config(overrides=()):
  """configs/demo.py:tiny with `a.b=value` overrides."""
  return load_config(TINY_CONFIG, overrides)


@pytest.fixture
def config():
  return tiny_config()


def random_batch(config, batch_size: int, seed: int = 0) -> Batch:
  """A batch of random inputs and targets shaped as the config says."""
  m = config.model
  rng = np.random.default_rng(seed)
  h, w = m.image_size
  speed = rng.uniform(0, 10, (batch_size, 1))
  steps = np.arange(1, m.horizon + 1)[None, :] * 0.5
  traj = np.stack(
    [speed * steps, rng.normal(0, 0.3, (batch_size, m.horizon)), np.zeros((batch_size, m.horizon))],
    -1,
  )
  if m.perception == "bev_raster":  # (B, 1, 1, Hr, Wr, C) {0, 1} rasters
    raster = (*config.data.raster_size, len(RASTER_CHANNELS))
    images = rng.integers(0, 2, (batch_size, 1, 1, *raster))
    future = rng.integers(0, 2, (batch_size, 1, *raster))
  else:
    images = rng.integers(0, 256, (batch_size, m.num_frames, m.num_views, h, w, 3))
    future = rng.integers(0, 256, (batch_size, m.num_views, h, w, 3))
  return Batch(
    images=jnp.asarray(images, jnp.uint8),
    status=jnp.asarray(rng.normal(size=(batch_size, 8)), jnp.float32),
    ego_motion=jnp.asarray(
      np.concatenate([speed, np.zeros_like(speed), rng.normal(0, 0.5, (batch_size, 2))], -1),
      jnp.float32,
    ),
    trajectory=jnp.asarray(traj, jnp.float32),
    bev_labels=jnp.asarray(rng.integers(0, m.bev_classes, (batch_size, *m.bev_size)), jnp.int32),
    future_images=jnp.asarray(future, jnp.uint8),
    has_future=jnp.asarray(rng.random(batch_size) < 0.7),
  )


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
  """A small synthetic world (3 logs of 20 frames, 2 train + 1 test, 1 hard) and its env vars."""
  from drivefuture_jax.data.synthetic import generate

  root = tmp_path_factory.mktemp("tiny_world")
  generate(
    root,
    num_logs=3,
    seed=5,
    image_size=(192, 108),
    frames_per_log=20,
    num_hard_logs=1,
    groups_per_log=1,
    pairs_per_group=1,
  )
  return {
    "OPENSCENE_DATA_ROOT": str(root / "openscene"),
    "NUPLAN_MAPS_ROOT": str(root / "maps"),
    "NAVSIM_EXP_ROOT": str(root / "exp"),
  }
