"""Latent dynamics predictor f_psi (paper Sec. 3.1, App. B.3).

K learned future queries Q_f attend, through L pre-LN decoder layers, to the joint context
C = [Z_t || E_tau] and give the trajectory-conditioned future latent Z_hat_{t+T}, (B, K, D).
The keys and values of the Z_t part of C do not depend on the trajectory: `scene_kv` projects
them once per scene, so the sampler's Tweedie branch only projects its own trajectory tokens.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.layers import DecoderLayer

Array = jax.Array
KV = tuple[Array, Array]


class LatentDynamicsPredictor(nnx.Module):
  """f_psi(Q_f; [Z_t || E_tau]) -> Z_hat_{t+T}."""

  def __init__(
    self,
    d_model: int,
    *,
    num_queries: int,
    num_layers: int,
    num_heads: int,
    ffn_dim: int,
    rngs: nnx.Rngs,
    dtype=jnp.float32,
  ):
    self.queries = nnx.Param(0.02 * jax.random.normal(rngs.params(), (num_queries, d_model)))
    self.layers = nnx.List(
      [DecoderLayer(d_model, num_heads, ffn_dim, rngs=rngs, dtype=dtype) for _ in range(num_layers)]
    )

  def scene_kv(self, z_t: Array) -> list[KV]:
    """Per-layer cross-attention keys/values of Z_t: (B, N, D) -> [(B, N, H, Dh)]."""
    return [layer.cross_attn.kv(z_t) for layer in self.layers]

  def predict(self, scene_kv: list[KV], e_tau: Array) -> Array:
    """Future latents for R trajectory intents per scene.

    Args:
      scene_kv: output of `scene_kv`, per layer (B, N, H, Dh).
      e_tau: trajectory tokens, (B, R, T, D).

    Returns:
      Z_hat_{t+T}, (B, R, K, D).
    """
    b, r, t, d = e_tau.shape
    e_flat = e_tau.reshape(b * r, t, d)
    q = jnp.broadcast_to(self.queries[...], (b * r, *self.queries.shape))
    for layer, (sk, sv) in zip(self.layers, scene_kv, strict=True):
      ek, ev = layer.cross_attn.kv(e_flat)
      n = sk.shape[1]
      sk = jnp.broadcast_to(sk[:, None], (b, r, *sk.shape[1:])).reshape(b * r, n, *sk.shape[2:])
      sv = jnp.broadcast_to(sv[:, None], (b, r, *sv.shape[1:])).reshape(b * r, n, *sv.shape[2:])
      q = layer(q, jnp.concatenate([sk, ek], axis=1), jnp.concatenate([sv, ev], axis=1))
    return q.reshape(b, r, *q.shape[1:])

  def __call__(self, z_t: Array, e_tau: Array) -> Array:
    """z_t: (B, N, D), e_tau: (B, T, D) -> Z_hat_{t+T} (B, K, D)."""
    return self.predict(self.scene_kv(z_t), e_tau[:, None])[:, 0]
