"""Training a config: warm start (train.init_from) from a planner trained without world model."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.diffusion.sampler import make_sample_fn
from drivefuture_jax.runs import build
from drivefuture_jax.runs.restore import load_trained_model, warm_start_params
from drivefuture_jax.runs.training import train_on
from drivefuture_jax.training.loop import ArrayTrainData
from tests.conftest import random_batch, tiny_config

TRAIN = ["train.epochs=1", "train.batch_size=2", "train.log_every=1"]


def _data(config, n=4):
  batch = random_batch(config, n, seed=3)
  arrays = {f.name: np.asarray(getattr(batch, f.name)) for f in dataclasses.fields(batch)}
  return lambda sharding, bs: ArrayTrainData(arrays, sharding, bs, seed=0)


@pytest.fixture(scope="module")
def old_run(tmp_path_factory):
  """A planner trained two steps without the world model (the paper's warm-start source)."""
  config = tiny_config(["model.use_wm=False", *TRAIN])
  workdir = tmp_path_factory.mktemp("no_wm")
  train_on(config, workdir, _data(config), progress=False, max_steps=2)
  return workdir


def test_warm_started_model_plans_as_the_old_planner(old_run):
  """Every array of the old planner copied, the future cross-attention zero: equal proposals."""
  config = tiny_config(TRAIN)
  graphdef, params = nnx.split(build.build_model(config, seed=5))
  params, report = warm_start_params(params, old_run)
  assert not report.unused and "step 2" in report.source
  assert any(p.startswith("world_model.") for p in report.new)
  assert any(".future_attn." in p for p in report.new)
  assert not any(p.startswith(("encoder.", "bev_head.")) for p in report.new)
  old = load_trained_model(old_run)
  batch = random_batch(config, 2, seed=9)
  keys = jax.random.split(jax.random.key(3), 2)
  schedule = build.diffusion_schedule(config)
  inputs = (batch.images, batch.status, batch.ego_motion, keys)
  sample_old = make_sample_fn(old.graphdef, schedule=schedule, config=build.sampler_config(config))
  sample_new = make_sample_fn(graphdef, schedule=schedule, config=build.sampler_config(config))
  a = sample_old(old.params, *inputs).proposals
  b = sample_new(params, *inputs).proposals
  np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-4)
  # and the model did change where it is new: without the copy the plans differ
  fresh = nnx.split(build.build_model(config, seed=5))[1]
  assert not np.allclose(np.asarray(sample_new(fresh, *inputs).proposals), np.asarray(a), atol=1e-2)


def test_init_from_warm_starts_a_new_run_once(old_run, tmp_path, capsys):
  config = tiny_config([*TRAIN, f"train.init_from='{old_run}'"])
  train_on(config, tmp_path, _data(config), progress=True, max_steps=1)
  out = capsys.readouterr().out
  assert f"warm start from {old_run}" in out and "| world_model.layers | - |" in out
  report = json.loads((tmp_path / "warm_start.json").read_text())
  assert report["copied"] and report["new"] and not report["unused"]
  stamp = (tmp_path / "warm_start.json").stat().st_mtime_ns
  # resuming continues from the run's own checkpoint: no second warm start
  train_on(config, tmp_path, _data(config), progress=True, max_steps=2)
  assert "warm start" not in capsys.readouterr().out
  assert (tmp_path / "warm_start.json").stat().st_mtime_ns == stamp
