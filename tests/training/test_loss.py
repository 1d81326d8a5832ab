"""The objective's switches: future supervision (implicit / MSE) and the combinations refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.adapter import pooled_future_target, pooled_grid
from drivefuture_jax.runs import build
from drivefuture_jax.training.loss import LossConfig, check_future_supervision, drivefuture_loss
from tests.conftest import random_batch, tiny_config


@pytest.mark.parametrize(
  "grid, k, expected",
  [((8, 8), 16, (4, 4)), ((8, 8), 4, (2, 2)), ((8, 8), 64, (8, 8)), ((4, 4), 8, (2, 4))],
)
def test_pooled_grid_tiles_the_bev_queries(grid, k, expected):
  assert pooled_grid(grid, k) == expected


def test_pooled_grid_refuses_queries_that_do_not_tile():
  with pytest.raises(ValueError, match="model.wm_queries"):
    pooled_grid((8, 8), 3)


def test_pooled_target_is_the_mean_of_each_cell():
  z = np.random.default_rng(0).normal(size=(2, 64, 5)).astype(np.float32)
  got = np.asarray(pooled_future_target(jnp.asarray(z), (8, 8), 16))
  grid = z.reshape(2, 8, 8, 5)
  for i in range(4):
    for j in range(4):
      cell = grid[:, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2].mean(axis=(1, 2))
      np.testing.assert_allclose(got[:, 4 * i + j], cell, rtol=1e-6, atol=1e-6)


def test_refused_combinations_name_the_fix():
  with pytest.raises(ValueError, match="future_supervision='mse'"):
    check_future_supervision(
      use_wm=True, use_wm_to_dit=False, use_interact=True, future_supervision="implicit"
    )
  with pytest.raises(ValueError, match="use_interact=False"):
    check_future_supervision(
      use_wm=True, use_wm_to_dit=True, use_interact=True, future_supervision="mse"
    )
  with pytest.raises(ValueError, match="use_wm_to_dit"):
    build.loss_config(tiny_config(["model.use_wm_to_dit=False"]))
  with pytest.raises(ValueError, match="train.future_supervision"):
    LossConfig(future_supervision="cosine")
  # no world model: nothing to supervise, every setting is fine
  check_future_supervision(
    use_wm=False, use_wm_to_dit=False, use_interact=True, future_supervision="implicit"
  )


def _grad_fn(overrides):
  """A jitted `has_future -> (loss, metrics, grads)` of the tiny model under `overrides`."""
  config = tiny_config(overrides)
  graphdef, params = nnx.split(build.build_model(config))
  batch = random_batch(config, 3)
  cfg = build.loss_config(config)

  @jax.jit
  def run(has_future):
    def loss(p):
      return drivefuture_loss(
        nnx.merge(graphdef, p),
        batch.replace(has_future=has_future),
        jax.random.key(0),
        alpha=0.5,
        schedule=DDPMSchedule(),
        cfg=cfg,
      )

    (value, metrics), grads = jax.value_and_grad(loss, has_aux=True)(params)
    return value, metrics, grads

  return lambda has_future: run(jnp.asarray(has_future))


def test_mse_supervision_trains_an_auxiliary_world_model():
  """use_wm_to_dit=False with MSE: the world model learns from the regression alone."""
  overrides = ["train.future_supervision='mse'", "model.use_interact=False"]
  grads_of = _grad_fn([*overrides, "model.use_wm_to_dit=False"])
  value, metrics, grads = grads_of([True, False, True])
  wm_norm = sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grads["world_model"]))
  assert wm_norm > 0 and float(metrics["future"]) > 0
  expected = 10.0 * metrics["plan"] + 10.0 * metrics["bev"] + 1.0 * metrics["future"]
  np.testing.assert_allclose(float(value), float(expected), rtol=1e-6)
  # without any future frame the regression has no target: the term is zero
  _, metrics, grads = grads_of([False, False, False])
  assert float(metrics["future"]) == 0.0
  assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grads["world_model"])) == 0.0


def test_implicit_supervision_has_no_regression_term():
  _, metrics, _ = _grad_fn([])([True, True, False])
  assert "future" not in metrics


def test_noise_samples_are_the_loss_of_the_scenes_repeated():
  """K draws per scene equal K copies of each scene with one draw each (same keys): the scene is
  encoded once and its copies share Z_t and the planning condition."""
  k = 3
  config = tiny_config(["train.p_gt=1.0", "train.p_kin=0.0", "train.p_null=0.0"])
  model = build.build_model(config)
  batch = random_batch(config, 2)
  repeated = jax.tree.map(lambda x: jnp.repeat(x, k, axis=0), batch)
  cfg = build.loss_config(config)

  def loss(b, noise_samples):
    c = LossConfig(**{**cfg.__dict__, "noise_samples": noise_samples})
    return drivefuture_loss(
      model, b, jax.random.key(3), alpha=0.5, schedule=DDPMSchedule(), cfg=c
    )[1]

  got, want = loss(batch, k), loss(repeated, 1)
  for name in ("plan", "bev", "loss"):
    np.testing.assert_allclose(float(got[name]), float(want[name]), rtol=1e-5, err_msg=name)
  # and the draws differ: one draw per scene is another estimate of the same expectation
  assert float(loss(batch, 1)["plan"]) != pytest.approx(float(got["plan"]), rel=1e-3)
  with pytest.raises(ValueError, match="train.noise_samples"):
    LossConfig(noise_samples=0)
