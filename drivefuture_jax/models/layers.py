"""Shared building blocks: mixed-precision linear and conv layers, attention, FFN, decoder layers.

Dimension letters used throughout the models:
  B scenes, P proposals, R rows per scene (proposals x branches), G attention groups,
  Q query tokens, M key/value tokens, L action tokens, T horizon, C action channels,
  N scene tokens, K future-latent tokens, D width, H heads, Dh head width.

Parameters are float32 `nnx.Param`s (convolutions live in backbones.py). Every matmul casts
its inputs to the compute dtype
(float32 or bfloat16) and accumulates in float32 (`preferred_element_type=jnp.float32`), so
bfloat16 compute keeps float32 parameters, accumulation and outputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx

Array = jax.Array


def mixed_matmul(x: Array, w: Array, dtype) -> Array:
  """x @ w with inputs cast to `dtype` and float32 accumulation; returns float32."""
  return jax.lax.dot_general(
    x.astype(dtype),
    w.astype(dtype),
    (((x.ndim - 1,), (0,)), ((), ())),
    preferred_element_type=jnp.float32,
  )


class Linear(nnx.Module):
  """Dense layer y = x W + b with float32 parameters and a configurable compute dtype."""

  def __init__(
    self,
    in_features: int,
    out_features: int,
    *,
    rngs: nnx.Rngs,
    use_bias: bool = True,
    zero_init: bool = False,
    dtype=jnp.float32,
  ):
    init = nnx.initializers.zeros if zero_init else nnx.initializers.xavier_uniform()
    self.kernel = nnx.Param(init(rngs.params(), (in_features, out_features), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((out_features,), jnp.float32)) if use_bias else None
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    y = mixed_matmul(x, self.kernel[...], self.dtype)
    if self.bias is not None:
      y = y + self.bias[...]
    return y


def dot_product_attention(q: Array, k: Array, v: Array, dtype=jnp.float32) -> Array:
  """Softmax attention.

  Args:
    q: queries, (G, Q, H, Dh).
    k: keys, (G, M, H, Dh).
    v: values, (G, M, H, Dh).
    dtype: compute dtype of the two matmuls (accumulation and softmax in float32).

  Returns:
    (G, Q, H, Dh) float32.
  """
  scale = 1.0 / math.sqrt(q.shape[-1])
  logits = jnp.einsum(
    "gqhd,gmhd->ghqm",
    (q * scale).astype(dtype),
    k.astype(dtype),
    preferred_element_type=jnp.float32,
  )
  weights = jax.nn.softmax(logits, axis=-1)
  return jnp.einsum(
    "ghqm,gmhd->gqhd", weights.astype(dtype), v.astype(dtype), preferred_element_type=jnp.float32
  )


class MultiHeadAttention(nnx.Module):
  """Multi-head attention whose keys and values can be projected once and reused.

  `kv(context)` projects a context to keys/values; `attend(x, k, v)` runs queries against them.
  Step-invariant contexts (scene tokens, null and kinematic future latents) are projected once per
  scene by the sampler and reused at every denoising step.
  """

  def __init__(
    self,
    d_model: int,
    num_heads: int,
    *,
    rngs: nnx.Rngs,
    zero_init_output: bool = False,
    dtype=jnp.float32,
  ):
    if d_model % num_heads:
      raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}")
    self.num_heads = num_heads
    self.head_dim = d_model // num_heads
    self.dtype = dtype
    self.query = Linear(d_model, d_model, rngs=rngs, dtype=dtype)
    self.key = Linear(d_model, d_model, rngs=rngs, dtype=dtype)
    self.value = Linear(d_model, d_model, rngs=rngs, dtype=dtype)
    self.out = Linear(d_model, d_model, rngs=rngs, zero_init=zero_init_output, dtype=dtype)

  def _heads(self, x: Array) -> Array:
    return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim)

  def kv(self, context: Array) -> tuple[Array, Array]:
    """context: (G, M, D) -> keys and values, each (G, M, H, Dh)."""
    return self._heads(self.key(context)), self._heads(self.value(context))

  def attend(self, x: Array, k: Array, v: Array) -> Array:
    """x: (G, Q, D) queries against keys/values (G, M, H, Dh) -> (G, Q, D)."""
    out = dot_product_attention(self._heads(self.query(x)), k, v, self.dtype)
    return self.out(out.reshape(*out.shape[:-2], -1))

  def __call__(self, x: Array, context: Array) -> Array:
    """x: (G, Q, D), context: (G, M, D) -> (G, Q, D)."""
    return self.attend(x, *self.kv(context))


class FeedForward(nnx.Module):
  """Two-layer GELU MLP."""

  def __init__(self, d_model: int, hidden: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
    self.fc1 = Linear(d_model, hidden, rngs=rngs, dtype=dtype)
    self.fc2 = Linear(hidden, d_model, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array) -> Array:
    return self.fc2(jax.nn.gelu(self.fc1(x)))


def layer_norm(d_model: int, rngs: nnx.Rngs) -> nnx.LayerNorm:
  return nnx.LayerNorm(d_model, epsilon=1e-5, rngs=rngs)


class DecoderLayer(nnx.Module):
  """Pre-LN transformer decoder layer: self-attention, cross-attention to a context, FFN.

  Q' = SA(LN(Q)) + Q;  Q'' = CA(LN(Q'), C) + Q';  Q''' = FFN(LN(Q'')) + Q''
  (paper eq. app_wm_decoder_layer).
  """

  def __init__(
    self, d_model: int, num_heads: int, ffn_dim: int, *, rngs: nnx.Rngs, dtype=jnp.float32
  ):
    self.norm_self = layer_norm(d_model, rngs)
    self.self_attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.norm_cross = layer_norm(d_model, rngs)
    self.cross_attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.norm_ffn = layer_norm(d_model, rngs)
    self.ffn = FeedForward(d_model, ffn_dim, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array, k: Array, v: Array) -> Array:
    """x: (G, Q, D); cross-attention keys/values (G, M, H, Dh) -> (G, Q, D)."""
    h = self.norm_self(x)
    x = x + self.self_attn(h, h)
    x = x + self.cross_attn.attend(self.norm_cross(x), k, v)
    return x + self.ffn(self.norm_ffn(x))


def sinusoidal_embedding(t: Array, dim: int, max_period: float = 10000.0) -> Array:
  """Sinusoidal embedding of (possibly fractional) timesteps: t (...,) -> (..., dim)."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = jnp.asarray(t, jnp.float32)[..., None] * freqs
  emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
  if dim % 2:
    emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
  return emb


def compiled_initialiser(
  make: Callable[[nnx.Rngs], nnx.Module],
) -> tuple[nnx.GraphDef, nnx.State, Callable[[Array], nnx.State]]:
  """(graphdef, abstract params, jitted `init(seed) -> params`) of the module `make(rngs)`.

  Eager initialisation dispatches every random initialiser separately (seconds per new shape on
  CPU); one jitted constructor costs one compilation, and the RngBitGenerator-based key
  (`unsafe_rbg`) compiles several times faster than threefry for hundreds of initialisers. The
  seed is an argument, so one program serves every seed.
  """
  build = lambda seed: make(nnx.Rngs(jax.random.key(seed, impl="unsafe_rbg")))
  graphdef, abstract = nnx.split(nnx.eval_shape(lambda: build(0)))
  return graphdef, abstract, jax.jit(lambda seed: nnx.split(build(seed))[1])
