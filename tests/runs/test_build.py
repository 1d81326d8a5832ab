"""Config sections to typed settings: every field reaches its object, bad values are refused."""

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from drivefuture_jax.diffusion.sampler import DDIMStep, DDPMStep
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.runs import build
from tests.conftest import tiny_config


def test_model_kwargs_name_every_constructor_argument():
  kwargs = build.model_kwargs(tiny_config())
  params = set(inspect.signature(DriveFuture.__init__).parameters) - {"self", "rngs"}
  assert set(kwargs) == params
  assert kwargs["d_model"] == 32 and kwargs["anchor_grid"] == (1, 4)
  assert kwargs["dtype"] == jnp.float32
  assert kwargs["perception"] == "camera" and kwargs["num_frames"] == 2
  raster = build.model_kwargs(tiny_config(["model.perception='bev_raster'"]))
  assert raster["perception"] == "bev_raster" and raster["raster_channels"] == 10
  assert (raster["num_frames"], raster["num_views"], raster["anchor_grid"]) == (1, 1, (6, 8))
  with pytest.raises(ValueError, match="model.dtype"):
    build.model_kwargs(tiny_config(["model.dtype='float16'"]))


def test_sampler_loss_and_train_settings_follow_the_config():
  config = tiny_config(
    [
      "sampler.method='ddim'",
      "sampler.rho=0.5",
      "train.p_gt=0.5",
      "train.p_kin=0.3",
      "train.p_null=0.2",
      "train.grad_accum=3",
      "train.learning_rate=2e-4",
      "train.latent_align_beta=0.5",
    ]
  )
  sampler = build.sampler_config(config)
  assert sampler.stepper == DDIMStep() and sampler.guidance.rho == 0.5
  assert sampler.num_proposals == 6 and sampler.num_steps == 10
  assert build.sampler_config(tiny_config()).stepper == DDPMStep()
  loss = build.loss_config(config)
  assert (loss.p_gt, loss.p_kin, loss.p_null) == (0.5, 0.3, 0.2)
  settings = build.train_settings(config)
  assert settings.optimizer.grad_accum == 3 and settings.optimizer.learning_rate == 2e-4
  step = settings.step_config(steps_per_epoch=7)
  assert step.steps_per_epoch == 7 and step.grad_accum == 3 and step.latent_align_beta == 0.5
  assert step.total_epochs == config.train.epochs
  with pytest.raises(ValueError, match="sum to 1"):
    build.loss_config(tiny_config(["train.p_gt=0.9"]))
  with pytest.raises(ValueError, match="train.optimizer"):
    build.train_settings(tiny_config(["train.optimizer='lion'"]))


def test_feature_settings_take_model_sizes_and_data_fields():
  config = tiny_config(["data.jpeg_quality=70", "data.allow_missing_history=True"])
  settings = build.feature_settings(config)
  assert settings.image_size == (32, 128) and settings.bev_size == (8, 16)
  assert settings.jpeg_quality == 70 and settings.allow_missing_history
  assert settings.num_poses == config.model.horizon


def test_record_is_json_ready_and_settings_are_frozen():
  config = tiny_config()
  record = build.record(config)
  assert record["model"]["image_size"] == [32, 128]
  with pytest.raises(dataclasses.FrozenInstanceError):
    build.train_settings(config).epochs = 3


def test_selection_is_medoid_in_the_sampler_and_checked():
  assert build.sampler_config(tiny_config(["sampler.selection='scorer'"])).selection == "medoid"
  assert build.sampler_config(tiny_config(["sampler.selection='mean'"])).selection == "mean"
  with pytest.raises(ValueError, match="sampler.selection"):
    build.sampler_config(tiny_config(["sampler.selection='best'"]))


def test_abstract_model_has_the_built_models_shapes():
  config = tiny_config()
  graphdef, abstract = build.abstract_model(config)
  built_graphdef, params = nnx.split(build.build_model(config, seed=0))
  assert graphdef == built_graphdef
  shapes = jax.tree.map(lambda a: (a.shape, a.dtype), abstract)
  assert shapes == jax.tree.map(lambda a: (a.shape, a.dtype), params)
