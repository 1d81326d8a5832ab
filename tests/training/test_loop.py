"""Training loop on in-memory batches: steps, exact resume from a checkpoint, NaN guard, config
mismatch refusal."""

import dataclasses
import sys

import jax
import numpy as np
import pytest

from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.runs.training import train_on
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.logging import MetricLogger, read_metrics
from drivefuture_jax.training.loop import ArrayTrainData, NonFiniteLossError, run_training
from tests.conftest import ROOT, random_batch, tiny_config


def _config(extra=()):
  return tiny_config(
    ["train.batch_size=2", "train.epochs=2", "train.log_every=1", "train.grad_accum=2", *extra]
  )


def _arrays(config, n=4):
  batch = random_batch(config, n, seed=3)
  return {f.name: np.asarray(getattr(batch, f.name)) for f in dataclasses.fields(batch)}


def _make_data(arrays):
  return lambda sharding, bs: ArrayTrainData(arrays, sharding, bs, seed=0)


def test_two_steps_then_resume_is_exact(tmp_path):
  config = _config()
  arrays = _arrays(config)
  full = train_on(config, tmp_path / "full", _make_data(arrays), progress=False, max_steps=4)
  assert full.step == 4
  part = train_on(config, tmp_path / "part", _make_data(arrays), progress=False, max_steps=2)
  assert part.step == 2
  resumed = train_on(config, tmp_path / "part", _make_data(arrays), progress=False, max_steps=4)
  assert resumed.step == 4
  for a, b in zip(
    jax.tree.leaves(full.state.params), jax.tree.leaves(resumed.state.params), strict=True
  ):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  full_losses = [r["loss"] for r in read_metrics(tmp_path / "full")]
  part_losses = [r["loss"] for r in read_metrics(tmp_path / "part")]
  assert full_losses == part_losses and len(full_losses) == 4
  rec = read_metrics(tmp_path / "full")[-1]
  for key in ("plan", "bev", "alpha", "lr", "grad_norm", "samples_per_s"):
    assert np.isfinite(rec[key])
  assert (tmp_path / "full" / "config.json").exists()
  assert list((tmp_path / "full" / "tensorboard").iterdir())


def test_config_mismatch_is_refused(tmp_path):
  config = _config()
  arrays = _arrays(config)
  train_on(config, tmp_path, _make_data(arrays), progress=False, max_steps=1)
  other = _config(["model.d_model=48", "model.num_heads=4"])
  with pytest.raises(CheckpointError, match="model.d_model"):
    train_on(other, tmp_path, _make_data(arrays), progress=False, max_steps=2)


def test_non_finite_loss_stops_without_saving(tmp_path):
  config = _config()
  arrays = _arrays(config)
  arrays["trajectory"] = arrays["trajectory"].copy()
  arrays["trajectory"][:] = np.nan
  with pytest.raises(NonFiniteLossError, match="non-finite plan loss at step 1"):
    train_on(config, tmp_path, _make_data(arrays), progress=False, max_steps=4)
  assert not list((tmp_path / "checkpoints").glob("[0-9]*"))


def test_wandb_project_is_a_config_field_with_a_clear_error_without_wandb(tmp_path, monkeypatch):
  config = load_config(ROOT / "configs" / "demo.py", ["train.wandb_project=my-project"])
  assert config.train.wandb_project == "my-project"
  monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
  with pytest.raises(ImportError, match="pip install wandb"):
    MetricLogger(tmp_path, wandb_project=config.train.wandb_project)


def test_validation_every_epoch_is_logged_as_its_own_split(tmp_path):
  """Loss parts on fixed validation batches at each epoch end (EMA params), beside training."""
  config = _config(["train.val_every_epochs=1", "train.ema_decay=0.5"])
  arrays = _arrays(config)
  val = {k: v[:2] for k, v in _arrays(config, n=2).items()}
  calls = []

  def val_data(sharding, global_batch):
    calls.append(global_batch)
    yield jax.device_put(val, sharding)

  run_training(
    tmp_path,
    _make_data(arrays),
    init_model=lambda: build.build_model(config),
    settings=build.train_settings(config),
    schedule=build.diffusion_schedule(config),
    loss=build.loss_config(config),
    record=build.record(config),
    val_data=val_data,
    progress=False,
  )
  train, val_records = read_metrics(tmp_path), read_metrics(tmp_path, split="val")
  assert len(train) == 4 and [r["step"] for r in val_records] == [2, 4]  # 2 steps per epoch
  assert calls == [2, 2] and all(r["batches"] == 1 for r in val_records)
  for r in val_records:
    assert {"loss", "plan", "bev"} <= set(r) and np.isfinite(r["loss"])
  # the same batches, sources and noise each time: the change is the parameters' alone
  assert val_records[0]["loss"] != val_records[1]["loss"]


def test_validation_without_a_full_batch_is_a_clear_error(tmp_path):
  config = _config()
  with pytest.raises(ValueError, match="no full batch"):
    run_training(
      tmp_path,
      _make_data(_arrays(config)),
      init_model=lambda: build.build_model(config),
      settings=build.train_settings(config),
      schedule=build.diffusion_schedule(config),
      loss=build.loss_config(config),
      record=build.record(config),
      val_data=lambda sharding, global_batch: iter(()),
      progress=False,
      max_steps=1,
    )
