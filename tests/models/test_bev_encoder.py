"""BEV encoder phi_enc and BEV semantic head (paper Sec. 3.1, App. C.1) on a tiny backbone: shapes,
anchor/view/frame embeddings, one frame versus two, the status token, batched equals per-example."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.backbones import TinyCNN
from drivefuture_jax.models.bev_encoder import BEVEncoder, BEVSemanticHead, pool_to_grid
from tests.numpy_params import numpy_params

B, F, V, IMG_H, IMG_W = 2, 2, 2, 16, 32
D, S, CLASSES = 16, 8, 3
ANCHOR_GRID = (1, 2)  # the stride-8 backbone gives 2 x 4 feature maps
BEV_GRID = (2, 2)
BEV_SIZE = (4, 8)
A = ANCHOR_GRID[0] * ANCHOR_GRID[1]
NQ = BEV_GRID[0] * BEV_GRID[1]


class EncoderAndHead(nnx.Module):
  def __init__(self, *, rngs: nnx.Rngs, dtype=jnp.float32):
    backbone = TinyCNN(width=4, stride=8, rngs=rngs, dtype=dtype)
    self.encoder = BEVEncoder(
      backbone,
      d_model=D,
      num_heads=2,
      ffn_dim=32,
      num_layers=1,
      num_frames=F,
      num_views=V,
      anchor_grid=ANCHOR_GRID,
      bev_grid=BEV_GRID,
      status_dim=S,
      rngs=rngs,
      dtype=dtype,
    )
    self.head = BEVSemanticHead(
      D,
      bev_grid=BEV_GRID,
      out_size=BEV_SIZE,
      num_classes=CLASSES,
      min_channels=4,
      rngs=rngs,
      dtype=dtype,
    )


def _build(seed=0, dtype=jnp.float32):
  """The modules with parameters drawn in numpy (`tests.numpy_params`; He-normal kernels)."""
  make = lambda: EncoderAndHead(rngs=nnx.Rngs(0), dtype=dtype)
  return numpy_params(make, seed=seed, kernel_gain=np.sqrt(2.0))


@functools.partial(jax.jit, static_argnums=0)
def _forward(graphdef, params, images, status):
  m = nnx.merge(graphdef, params)
  z_t, bev = m.encoder(images, status)
  return {
    "tokens": m.encoder.image_tokens(images),
    "z_t": z_t,
    "bev": bev,
    "logits": m.head(bev),
    "status": m.encoder.status_token(status),
  }


def _inputs(seed=0, b=B, f=F):
  rng = np.random.default_rng(seed)
  images = jnp.asarray(rng.integers(0, 256, (b, f, V, IMG_H, IMG_W, 3)), jnp.uint8)
  return images, jnp.asarray(rng.standard_normal((b, S)), jnp.float32)


@pytest.fixture(scope="module")
def model():
  return _build()


def test_state_is_params_only():
  m = nnx.eval_shape(lambda: EncoderAndHead(rngs=nnx.Rngs(0)))
  assert not jax.tree.leaves(nnx.state(m, nnx.Not(nnx.Param)))


def test_shapes_of_tokens_latent_and_logits(model):
  graphdef, params = model
  out = _forward(graphdef, params, *_inputs())
  assert out["tokens"].shape == (B, F * V * A, D)
  assert out["z_t"].shape == (B, NQ + 1, D)  # Z_t = [BEV tokens || status token]
  assert out["bev"].shape == (B, NQ, D)
  assert out["logits"].shape == (B, *BEV_SIZE, CLASSES)
  assert all(x.dtype == jnp.float32 for x in out.values())
  head = nnx.merge(graphdef, params).head
  assert head.sizes == ((4, 4), (4, 8))  # doubling, capped at the map size per axis


def test_z_t_is_bev_tokens_then_status_token(model):
  graphdef, params = model
  images, status = _inputs(1)
  out = _forward(graphdef, params, images, status)
  np.testing.assert_array_equal(out["z_t"][:, :NQ], out["bev"])
  np.testing.assert_array_equal(out["z_t"][:, NQ:], out["status"])
  other_status = _forward(graphdef, params, images, -status)
  other_images = _forward(graphdef, params, images[::-1], status)
  np.testing.assert_array_equal(other_status["bev"], out["bev"])  # images only
  np.testing.assert_array_equal(other_images["status"], out["status"])  # status only
  assert np.abs(np.asarray(other_status["status"] - out["status"])).max() > 1e-4
  assert np.abs(np.asarray(other_images["bev"] - out["bev"])).max() > 1e-4


def test_anchor_view_and_frame_embeddings_tag_the_image_tokens(model):
  """One image in every (frame, view) slot: tokens differ exactly by the view and frame
  embeddings (design choice 5: the frame embedding tells t from t - 0.5 s)."""
  graphdef, params = model
  images, status = _inputs(2)
  same = jnp.broadcast_to(images[:, :1, :1], images.shape)
  tokens = np.asarray(_forward(graphdef, params, same, status)["tokens"]).reshape(B, F, V, A, D)
  enc = nnx.merge(graphdef, params).encoder
  frame, view = np.asarray(enc.frame_embed[...]), np.asarray(enc.view_embed[...])
  np.testing.assert_allclose(
    tokens[:, 1] - tokens[:, 0], np.broadcast_to(frame[1] - frame[0], (B, V, A, D)), atol=1e-5
  )
  np.testing.assert_allclose(
    tokens[:, :, 1] - tokens[:, :, 0], np.broadcast_to(view[1] - view[0], (B, F, A, D)), atol=1e-5
  )
  # and the frames are told apart downstream: swapping t and t - 0.5 s changes the BEV tokens
  out = _forward(graphdef, params, images, status)
  swapped = _forward(graphdef, params, images[:, ::-1], status)
  assert np.abs(np.asarray(swapped["bev"] - out["bev"])).max() > 1e-4


def test_single_frame_versus_two_frames(model):
  """F = 1 encodes the current frame alone; its tokens are the first frame's tokens of F = 2."""
  graphdef, params = model
  images, status = _inputs(3)
  two = _forward(graphdef, params, images, status)
  one = _forward(graphdef, params, images[:, :1], status)
  assert one["tokens"].shape == (B, V * A, D) and one["z_t"].shape == (B, NQ + 1, D)
  np.testing.assert_allclose(one["tokens"], two["tokens"][:, : V * A], rtol=1e-5, atol=1e-5)
  assert np.abs(np.asarray(one["bev"] - two["bev"])).max() > 1e-4


def test_too_many_frames_or_wrong_views_is_an_error(model):
  graphdef, params = model
  images, status = _inputs(4)
  encode = lambda p, images: nnx.merge(graphdef, p).encoder(images, status)
  three_frames = jnp.concatenate([images, images[:, :1]], axis=1)
  with pytest.raises(ValueError, match="at most 2 frames and exactly 2 views"):
    jax.eval_shape(encode, params, three_frames)
  with pytest.raises(ValueError, match="1 views"):
    jax.eval_shape(encode, params, images[:, :, :1])


def test_batched_equals_per_example_and_is_deterministic(model):
  graphdef, params = model
  images, status = _inputs(5)
  batched = _forward(graphdef, params, images, status)
  again = _forward(graphdef, params, images, status)
  chex.assert_trees_all_equal(batched, again)
  for i in range(B):
    one = _forward(graphdef, params, images[i : i + 1], status[i : i + 1])
    chex.assert_trees_all_close(
      jax.tree.map(lambda x, i=i: x[i : i + 1], batched), one, rtol=1e-5, atol=1e-5
    )


def _equations(jaxpr):
  """All equations of a jaxpr, including those of nested jaxprs (jit, custom_jvp, ...)."""
  for eqn in jaxpr.eqns:
    yield eqn
    for param in eqn.params.values():
      for sub in param if isinstance(param, tuple | list) else (param,):
        inner = getattr(sub, "jaxpr", sub)
        if hasattr(inner, "eqns"):
          yield from _equations(inner)


def test_bfloat16_compute_keeps_float32_params_and_outputs():
  """dtype=bfloat16: every matmul and convolution of backbone, encoder and head takes bfloat16
  operands and accumulates to float32; parameters and outputs stay float32."""
  graphdef, params = _build(dtype=jnp.bfloat16)
  assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype(jnp.float32)}
  images, status = _inputs(7)
  jaxpr = jax.make_jaxpr(lambda p, i, s: _forward.__wrapped__(graphdef, p, i, s))(
    params, images, status
  )
  # jax.image.resize (the head's bilinear upsampling) interpolates with float32 matmuls at
  # HIGHEST precision: resampling, not a layer
  heavy = [
    e
    for e in _equations(jaxpr.jaxpr)
    if e.primitive.name in ("dot_general", "conv_general_dilated")
    and e.params.get("precision") != (jax.lax.Precision.HIGHEST,) * 2
  ]
  assert {e.primitive.name for e in heavy} == {"dot_general", "conv_general_dilated"}
  for e in heavy:
    assert [v.aval.dtype for v in e.invars] == [jnp.bfloat16] * 2, e
    assert e.outvars[0].aval.dtype == jnp.float32, e
  assert all(v.aval.dtype == jnp.float32 for v in jaxpr.jaxpr.outvars)


def test_pool_to_grid_block_means_against_numpy():
  x = np.random.default_rng(6).standard_normal((2, 4, 6, 3)).astype(np.float32)
  pool = jax.jit(pool_to_grid, static_argnums=1)
  ref = x.reshape(2, 2, 2, 3, 2, 3).mean(axis=(2, 4))
  np.testing.assert_allclose(pool(jnp.asarray(x), (2, 3)), ref, rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(pool(jnp.asarray(x), (4, 6)), x)
  resized = pool(jnp.asarray(x), (3, 4))  # not a divisor: antialiased resize
  assert resized.shape == (2, 3, 4, 3)
  np.testing.assert_allclose(np.asarray(resized).mean(), x.mean(), atol=0.1)


def test_semantic_head_upsamples_by_doubling_to_the_exact_size():
  rngs = nnx.Rngs(0)
  head = BEVSemanticHead(8, bev_grid=(2, 2), out_size=(8, 6), num_classes=3, rngs=rngs)
  assert head.sizes == ((4, 4), (8, 6))  # the last step stops at the map's size
  logits = head(jnp.zeros((1, 4, 8)))
  assert logits.shape == (1, 8, 6, 3)
  with pytest.raises(ValueError, match="only upsamples"):
    BEVSemanticHead(8, bev_grid=(4, 4), out_size=(2, 8), num_classes=3, rngs=rngs)
