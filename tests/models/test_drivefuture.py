"""Whole-model properties: Params-only state, zero-initialised future attention, gradient flow,
and the paper's shapes at navtrain size (jax.eval_shape, nothing allocated)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.diffusion.sampler import pfg_sample
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.drivefuture import (
  DriveFuture,
)
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.training.loss import LossConfig, drivefuture_loss
from tests.conftest import ROOT, random_batch, tiny_config


@pytest.fixture(scope="module")
def model():
  return build.build_model(tiny_config())


def test_state_is_params_only(model):
  assert not jax.tree.leaves(nnx.state(model, nnx.Not(nnx.Param)))


def test_zero_init_future_attention_ignores_future_latent(config, model):
  batch = random_batch(config, 2)
  z_t, _ = model.encode(batch.images, batch.status)
  a_s = jax.random.normal(jax.random.key(0), (2, 8, 4))
  t = jnp.array([3, 70])
  z1 = jax.random.normal(jax.random.key(1), (2, config.model.wm_queries, config.model.d_model))
  out1 = model.planner(a_s, t, z_t, z1)
  out2 = model.planner(a_s, t, z_t, 100.0 * z1)
  np.testing.assert_array_equal(np.asarray(out1), np.asarray(out2))
  assert np.abs(np.asarray(out1)).sum() > 0


def _loss_fn(model, alpha=0.7):
  graphdef, params = nnx.split(model)
  cfg = LossConfig(p_gt=1.0, p_kin=0.0, p_null=0.0, lambda_bev=0.0)

  def loss(p, batch):
    return drivefuture_loss(
      nnx.merge(graphdef, p),
      batch,
      jax.random.key(0),
      alpha=alpha,
      schedule=DDPMSchedule(),
      cfg=cfg,
    )[0]

  return params, loss


def _non_zero(tree):
  return sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(tree)) > 0


@pytest.fixture(scope="module")
def trained_looking():
  """A model whose future attention is no longer zero (zero-init blocks the world model's grads)."""
  model = build.build_model(tiny_config())
  for i, blk in enumerate(model.planner.blocks):
    shape = blk.future_attn.out.kernel[...].shape
    blk.future_attn.out.kernel[...] = 0.1 * jax.random.normal(jax.random.key(i), shape)
  return model


def test_plan_loss_reaches_world_model_and_adapter(config, trained_looking):
  params, loss = _loss_fn(trained_looking)
  batch = random_batch(config, 4).replace(has_future=jnp.ones(4, bool))
  grads = jax.jit(jax.grad(loss))(params, batch)
  assert _non_zero(grads["world_model"])
  assert _non_zero(grads["adapter"])
  assert _non_zero(grads["encoder"])


def test_future_branch_receives_no_gradient(config, trained_looking):
  """The loss depends on the future images (through the adapter's keys/values) but no gradient
  flows back into them: Z_fut = sg(phi_enc(I_{t+T})). Images are passed as floats to see it."""
  params, loss = _loss_fn(trained_looking, alpha=1.0)
  batch = random_batch(config, 4).replace(has_future=jnp.ones(4, bool))
  batch = batch.replace(
    images=batch.images.astype(jnp.float32), future_images=batch.future_images.astype(jnp.float32)
  )
  loss_of_images = jax.jit(
    lambda cur, fut: loss(params, batch.replace(images=cur, future_images=fut))
  )
  g_cur, g_fut = jax.grad(loss_of_images, argnums=(0, 1))(batch.images, batch.future_images)
  assert float(jnp.abs(g_cur).sum()) > 0
  assert float(jnp.abs(g_fut).sum()) == 0.0
  # ...while the future images do change the loss
  changed = loss_of_images(batch.images, batch.future_images[::-1])
  assert float(changed) != float(loss_of_images(batch.images, batch.future_images))


def test_navtrain_shapes_with_eval_shape():
  config = load_config(ROOT / "configs" / "navtrain.py")
  graphdef, params = build.abstract_model(config)
  b = 2
  h, w = config.model.image_size
  images = jax.ShapeDtypeStruct((b, 2, 2, h, w, 3), jnp.uint8)
  status = jax.ShapeDtypeStruct((b, 8), jnp.float32)

  def encode(p, images, status):
    m = nnx.merge(graphdef, p)
    z_t, bev = m.encode(images, status)
    return z_t, bev, m.world_model(z_t, m.tokenizer.null((b,)))

  z_t, bev, z_hat = jax.eval_shape(encode, params, images, status)
  assert z_t.shape == (b, 65, 256)
  assert bev.shape == (b, 128, 256, 7)
  assert z_hat.shape == (b, 16, 256)

  sconf = build.sampler_config(config)

  def sample(p, z_t, motion, keys):
    return pfg_sample(
      nnx.merge(graphdef, p), z_t, motion, keys, schedule=DDPMSchedule(), config=sconf
    )

  out = jax.eval_shape(
    sample,
    params,
    z_t,
    jax.ShapeDtypeStruct((b, 4), jnp.float32),
    jax.eval_shape(lambda: jax.random.split(jax.random.key(0), b)),
  )
  assert out.proposals.shape == (b, 100, 8, 3)
  assert out.selected.shape == (b, 8, 3)


@pytest.mark.parametrize(
  "overrides",
  [
    ["model.use_wm=False"],
    ["model.use_interact=False"],
    ["model.action_tokens='per_step'"],
    ["train.future_supervision='mse'", "model.use_interact=False"],
    ["train.future_supervision='mse'", "model.use_interact=False", "model.use_wm_to_dit=False"],
  ],
)
def test_ablation_switches_build_and_trace(overrides):
  """Every switch builds and traces the loss (abstractly: the numerics are tested above)."""
  config = tiny_config(overrides)
  kwargs = build.model_kwargs(config)
  abstract = nnx.eval_shape(lambda: DriveFuture(**kwargs, rngs=nnx.Rngs(0)))
  graphdef, params = nnx.split(abstract)
  batch = random_batch(config, 2)

  def loss(p):
    return drivefuture_loss(
      nnx.merge(graphdef, p),
      batch,
      jax.random.key(0),
      alpha=0.5,
      schedule=DDPMSchedule(),
      cfg=build.loss_config(config),
    )[0]

  assert jax.eval_shape(loss, params).shape == ()
  names = set(params.keys())
  assert ("world_model" in names) == config.model.use_wm
  assert ("adapter" in names) == (config.model.use_wm and config.model.use_interact)
  has_future_attn = "future_attn" in params["planner"]["blocks"][0]
  assert has_future_attn == (config.model.use_wm and config.model.use_wm_to_dit)


def test_bev_raster_perception_trains_and_samples():
  """The privileged-perception path: a raster stem into the same BEV tokens, the rest unchanged."""
  config = tiny_config(["model.perception='bev_raster'"])
  model = build.build_model(config)
  camera = build.build_model(tiny_config())
  assert model.perception == "bev_raster" and model.encoder.backbone.in_channels == 10
  raster_params = nnx.state(model, nnx.Param)
  camera_params = nnx.state(camera, nnx.Param)
  # everything after the BEV tokens has the camera model's shapes
  for part in ("planner", "world_model", "adapter", "tokenizer", "bev_head"):
    assert jax.tree.map(jnp.shape, raster_params[part]) == jax.tree.map(
      jnp.shape, camera_params[part]
    ), part
  batch = random_batch(config, 2)
  assert batch.images.shape == (2, 1, 1, 24, 32, 10)
  z_t, logits = model.encode(batch.images, batch.status)
  n_bev = int(np.prod(config.model.bev_grid))
  assert z_t.shape == (2, n_bev + 1, config.model.d_model)
  assert logits.shape == (2, *config.model.bev_size, config.model.bev_classes)
  assert model.encode_future(batch.future_images).shape == (2, n_bev, config.model.d_model)
  params, loss = _loss_fn(model)
  value, grads = jax.value_and_grad(loss)(params, batch)
  assert np.isfinite(float(value))
  assert _non_zero(grads["encoder"]["backbone"])
  out = pfg_sample(
    model,
    z_t,
    batch.ego_motion,
    jax.random.split(jax.random.key(0), 2),
    schedule=DDPMSchedule(),
    config=build.sampler_config(config),
  )
  assert out.proposals.shape[:2] == (2, config.sampler.num_proposals)
  assert np.isfinite(np.asarray(out.proposals)).all()


def test_bev_raster_perception_refuses_camera_settings():
  kwargs = build.model_kwargs(tiny_config(["model.perception='bev_raster'"]))
  with pytest.raises(ValueError, match="one frame of one view"):
    nnx.eval_shape(lambda: DriveFuture(**{**kwargs, "num_frames": 2}, rngs=nnx.Rngs(0)))
  with pytest.raises(ValueError, match="raster_channels"):
    nnx.eval_shape(lambda: DriveFuture(**{**kwargs, "raster_channels": None}, rngs=nnx.Rngs(0)))
  with pytest.raises(ValueError, match="model.perception must be one of"):
    build.model_kwargs(tiny_config(["model.perception='lidar'"]))
  with pytest.raises(ValueError, match="drop model.backbone_weights"):
    build.backbone_weights(
      tiny_config(["model.perception='bev_raster'", "model.backbone_weights='/x.pth'"])
    )
