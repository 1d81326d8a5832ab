"""Shared layers: mixed-precision Linear, attention with reusable keys/values, the pre-LN decoder
layer and the sinusoidal timestep embedding, each against a plain-numpy version."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.layers import (
  DecoderLayer,
  FeedForward,
  Linear,
  MultiHeadAttention,
  compiled_initialiser,
  dot_product_attention,
  mixed_matmul,
  sinusoidal_embedding,
)
from tests.numpy_params import numpy_params

D, H = 8, 2


def _normal(seed, shape, scale=1.0):
  return scale * np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _bf16_round(x):
  """Rounds float32 values to the nearest bfloat16 and back (round-to-nearest-even)."""
  return np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32))


# ----------------------------------------------------------------------------- numpy references


def np_softmax(x, axis=-1):
  x = x - x.max(axis=axis, keepdims=True)
  e = np.exp(x)
  return e / e.sum(axis=axis, keepdims=True)


def np_gelu_tanh(x):
  return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def np_layer_norm(x, scale, bias, eps=1e-5):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * scale + bias


def np_linear(lin, x):
  return x @ np.asarray(lin.kernel[...]) + np.asarray(lin.bias[...])


def np_mha(mha, x, context):
  """Softmax(Q K^T / sqrt(Dh)) V per head, with the module's projection weights."""
  g, q_len, d = x.shape
  h = mha.num_heads
  dh = d // h
  q = np_linear(mha.query, x).reshape(g, q_len, h, dh)
  k = np_linear(mha.key, context).reshape(g, -1, h, dh)
  v = np_linear(mha.value, context).reshape(g, -1, h, dh)
  w = np_softmax(np.einsum("gqhd,gmhd->ghqm", q, k) / math.sqrt(dh))
  out = np.einsum("ghqm,gmhd->gqhd", w, v).reshape(g, q_len, d)
  return np_linear(mha.out, out)


def np_ln(norm, x):
  return np_layer_norm(x, np.asarray(norm.scale[...]), np.asarray(norm.bias[...]))


def np_decoder_layer(layer, x, context):
  """Q' = SA(LN(Q)) + Q;  Q'' = CA(LN(Q'), C) + Q';  Q''' = FFN(LN(Q'')) + Q''."""
  h = np_ln(layer.norm_self, x)
  x = x + np_mha(layer.self_attn, h, h)
  x = x + np_mha(layer.cross_attn, np_ln(layer.norm_cross, x), context)
  h = np_ln(layer.norm_ffn, x)
  ffn = np_linear(layer.ffn.fc2, np_gelu_tanh(np_linear(layer.ffn.fc1, h)))
  return x + ffn


def np_sinusoid(t, dim, max_period=10000.0):
  """[cos(t w_0) .. cos(t w_{h-1}), sin(t w_0) .. sin(t w_{h-1})], w_i = P^(-i/h), h = dim // 2."""
  t = np.asarray(t, np.float64)
  half = dim // 2
  out = np.zeros((*t.shape, dim))
  for i in range(half):
    w = max_period ** (-i / half)
    out[..., i] = np.cos(t * w)
    out[..., half + i] = np.sin(t * w)
  return out


def _built(make, seed=0):
  """`make()` with its parameters drawn in numpy (`tests.numpy_params`), so the references
  check every parameter (and no initialiser has to compile)."""
  return nnx.merge(*numpy_params(make, seed=seed))


def _jit(fn):
  """jax.jit of `fn(module, *args)` over the module's parameters."""

  def call(module, *args):
    graphdef, params = nnx.split(module)
    return jax.jit(lambda p, *a: fn(nnx.merge(graphdef, p), *a))(params, *args)

  return call


# ----------------------------------------------------------------------------- Linear


def test_linear_float32_matches_numpy_and_keeps_float32_params():
  lin = _built(lambda: Linear(5, 3, rngs=nnx.Rngs(0)))
  x = _normal(1, (2, 4, 5))
  y = _jit(lambda m, x: m(x))(lin, jnp.asarray(x))
  assert y.shape == (2, 4, 3) and y.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(y), np_linear(lin, x), rtol=1e-5, atol=1e-5)


def test_linear_bfloat16_computes_in_bfloat16_with_float32_params_and_output():
  lin = _built(lambda: Linear(16, 8, rngs=nnx.Rngs(0), dtype=jnp.bfloat16))
  x = _normal(2, (3, 16))
  y = _jit(lambda m, x: m(x))(lin, jnp.asarray(x))
  assert y.dtype == jnp.float32
  # bf16 x bf16 products are exact in float32: the result is the float32 matmul of the rounded
  # operands, and it differs from the full float32 matmul by the rounding
  w = np.asarray(lin.kernel[...])
  b = np.asarray(lin.bias[...])
  ref = _bf16_round(x).astype(np.float64) @ _bf16_round(w).astype(np.float64) + b
  np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)
  assert np.abs(np.asarray(y) - (x @ w + b)).max() > 1e-4
  # the matmul itself takes bf16 operands and accumulates in float32
  jaxpr = jax.make_jaxpr(lin)(jnp.asarray(x))
  dots = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "dot_general"]
  assert len(dots) == 1
  assert [v.aval.dtype for v in dots[0].invars] == [jnp.bfloat16, jnp.bfloat16]
  assert dots[0].outvars[0].aval.dtype == jnp.float32


def test_real_initialisers_keep_float32_params_under_bfloat16_compute():
  """The constructors themselves (not the numpy fill above): float32 parameters, zero biases,
  and `zero_init` zeroes the kernel."""
  lin = Linear(4, 3, rngs=nnx.Rngs(0), dtype=jnp.bfloat16)
  assert lin.kernel[...].dtype == jnp.float32 and lin.bias[...].dtype == jnp.float32
  assert np.abs(np.asarray(lin.kernel[...])).min() > 0
  np.testing.assert_array_equal(np.asarray(lin.bias[...]), 0.0)
  zero = Linear(4, 3, rngs=nnx.Rngs(0), zero_init=True)
  np.testing.assert_array_equal(np.asarray(zero.kernel[...]), 0.0)
  assert Linear(4, 3, rngs=nnx.Rngs(0), use_bias=False).bias is None


def test_mixed_matmul_contracts_the_last_axis():
  x, w = _normal(3, (2, 3, 4)), _normal(4, (4, 5))
  got = jax.jit(mixed_matmul, static_argnums=2)(jnp.asarray(x), jnp.asarray(w), jnp.float32)
  assert got.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got), x @ w, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- attention


def test_dot_product_attention_matches_numpy():
  q, k, v = _normal(0, (2, 3, H, 4)), _normal(1, (2, 5, H, 4)), _normal(2, (2, 5, H, 4))
  got = jax.jit(dot_product_attention)(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v))
  w = np_softmax(np.einsum("gqhd,gmhd->ghqm", q, k) / 2.0)
  ref = np.einsum("ghqm,gmhd->gqhd", w, v)
  assert got.shape == (2, 3, H, 4) and got.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-5)


def test_multi_head_attention_matches_numpy_and_groups_are_independent():
  mha = _built(lambda: MultiHeadAttention(D, H, rngs=nnx.Rngs(0)))
  x, ctx = _normal(1, (3, 2, D)), _normal(2, (3, 5, D))
  call = _jit(lambda m, x, c: m(x, c))
  got = call(mha, jnp.asarray(x), jnp.asarray(ctx))
  assert got.shape == (3, 2, D)
  np.testing.assert_allclose(np.asarray(got), np_mha(mha, x, ctx), rtol=1e-4, atol=1e-5)
  one = call(mha, jnp.asarray(x[1:2]), jnp.asarray(ctx[1:2]))
  chex.assert_trees_all_close(got[1:2], one, rtol=1e-6, atol=1e-6)


def test_precomputed_keys_values_equal_attention_in_one_go():
  """kv(context) once, reused for other queries and concatenated with other contexts' keys, gives
  what attention over the joined context computes directly (the DiT's [e_s || Z_t])."""
  mha = _built(lambda: MultiHeadAttention(D, H, rngs=nnx.Rngs(0)))
  x1, x2 = jnp.asarray(_normal(1, (2, 3, D))), jnp.asarray(_normal(2, (2, 4, D)))
  ctx_a, ctx_b = jnp.asarray(_normal(3, (2, 1, D))), jnp.asarray(_normal(4, (2, 6, D)))

  def both(m, x1, x2, ctx_a, ctx_b):
    k, v = m.kv(ctx_b)  # projected once
    ka, va = m.kv(ctx_a)
    hoisted = (
      m.attend(x1, k, v),
      m.attend(x2, k, v),
      m.attend(x1, jnp.concatenate([ka, k], 1), jnp.concatenate([va, v], 1)),
    )
    direct = (m(x1, ctx_b), m(x2, ctx_b), m(x1, jnp.concatenate([ctx_a, ctx_b], 1)))
    return hoisted, direct

  hoisted, direct = _jit(both)(mha, x1, x2, ctx_a, ctx_b)
  k, v = jax.eval_shape(mha.kv, ctx_b)
  assert k.shape == v.shape == (2, 6, H, D // H)
  chex.assert_trees_all_close(hoisted, direct, rtol=1e-5, atol=1e-6)
  ref = np_mha(mha, np.asarray(x1), np.concatenate([ctx_a, ctx_b], 1))
  np.testing.assert_allclose(np.asarray(hoisted[2]), ref, rtol=1e-4, atol=1e-5)


def test_zero_init_output_attention_is_zero_and_width_is_checked():
  mha = MultiHeadAttention(D, H, rngs=nnx.Rngs(0), zero_init_output=True)
  np.testing.assert_array_equal(np.asarray(mha.out.kernel[...]), 0.0)
  np.testing.assert_array_equal(np.asarray(mha.out.bias[...]), 0.0)
  assert np.abs(np.asarray(mha.query.kernel[...])).max() > 0
  with pytest.raises(ValueError, match="not divisible by num_heads"):
    MultiHeadAttention(10, 4, rngs=nnx.Rngs(0))


def test_bfloat16_attention_is_close_to_float32():
  f32 = _built(lambda: MultiHeadAttention(D, H, rngs=nnx.Rngs(0)))
  bf16 = _built(lambda: MultiHeadAttention(D, H, rngs=nnx.Rngs(0), dtype=jnp.bfloat16))
  chex.assert_trees_all_equal(nnx.state(f32, nnx.Param), nnx.state(bf16, nnx.Param))
  x, ctx = jnp.asarray(_normal(1, (2, 3, D))), jnp.asarray(_normal(2, (2, 4, D)))
  call = _jit(lambda m, x, c: m(x, c))
  lo, hi = call(bf16, x, ctx), call(f32, x, ctx)
  assert lo.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(lo), np.asarray(hi), rtol=0.05, atol=0.05)
  assert np.abs(np.asarray(lo) - np.asarray(hi)).max() > 0


# ----------------------------------------------------------------------------- FFN, decoder layer


def test_feed_forward_matches_numpy_tanh_gelu():
  ffn = _built(lambda: FeedForward(D, 12, rngs=nnx.Rngs(0)))
  x = _normal(1, (2, 3, D))
  ref = np_linear(ffn.fc2, np_gelu_tanh(np_linear(ffn.fc1, x)))
  got = _jit(lambda m, x: m(x))(ffn, jnp.asarray(x))
  np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-5)


def test_decoder_layer_matches_paper_equation():
  layer = _built(lambda: DecoderLayer(D, H, 16, rngs=nnx.Rngs(0)))
  x, ctx = _normal(1, (2, 3, D)), _normal(2, (2, 5, D))
  got = _jit(lambda m, x, c: m(x, *m.cross_attn.kv(c)))(layer, jnp.asarray(x), jnp.asarray(ctx))
  np.testing.assert_allclose(np.asarray(got), np_decoder_layer(layer, x, ctx), rtol=1e-4, atol=1e-4)


def test_state_is_params_only():
  layer = nnx.eval_shape(lambda: DecoderLayer(D, H, 16, rngs=nnx.Rngs(0)))
  assert not jax.tree.leaves(nnx.state(layer, nnx.Not(nnx.Param)))
  assert jax.tree.leaves(nnx.state(layer, nnx.Param))


# ----------------------------------------------------------------------------- timestep embedding


@pytest.mark.parametrize("dim", [8, 7])
def test_sinusoidal_embedding_matches_numpy(dim):
  t = np.array([[0.0, 1.0, 2.5], [17.0, 99.0, 0.25]])
  got = jax.jit(sinusoidal_embedding, static_argnums=1)(jnp.asarray(t), dim)
  assert got.shape == (2, 3, dim) and got.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got), np_sinusoid(t, dim), atol=1e-4)
  # t = 0: cosines are one, sines (and the odd padding) are zero
  np.testing.assert_allclose(np.asarray(got[0, 0, : dim // 2]), 1.0)
  np.testing.assert_allclose(np.asarray(got[0, 0, dim // 2 :]), 0.0)


def test_sinusoidal_embedding_separates_timesteps():
  emb = np.asarray(jax.jit(sinusoidal_embedding, static_argnums=1)(jnp.arange(100), 32))
  dist = np.linalg.norm(emb[:, None] - emb[None], axis=-1)
  assert dist[~np.eye(100, dtype=bool)].min() > 1e-2


def test_compiled_initialiser_serves_every_seed_with_its_shapes():
  graphdef, abstract, init = compiled_initialiser(lambda rngs: Linear(3, 5, rngs=rngs))
  a, b, c = init(jnp.uint32(0)), init(jnp.uint32(0)), init(jnp.uint32(1))
  chex.assert_trees_all_equal(a, b)
  assert not np.array_equal(np.asarray(a["kernel"][...]), np.asarray(c["kernel"][...]))
  shapes = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)
  assert shapes(abstract) == shapes(a)
  assert isinstance(nnx.merge(graphdef, a), Linear)
