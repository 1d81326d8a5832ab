"""BEV encoder phi_enc and BEV semantic head (paper Sec. 3.1 and App. C.1).

With privileged perception (`perception="bev_raster"`, not the paper's model) the backbone is a
conv stem over the ground-truth raster, one frame and one view; everything else is the same.

Both temporal frames and both panoramas go through one shared backbone; each view's features are
pooled onto the anchor grid (16 x 64 at paper size), projected to width D and tagged with anchor
position, view and frame embeddings (design choice 5: the frame embedding tells t from t - 0.5 s).
The learnable BEV queries (8 x 8 = 64) attend to all image tokens through pre-LN decoder layers;
an ego-status token is appended: Z_t = [BEV tokens || status token], (B, 65, D) at paper size.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.backbones import Conv
from drivefuture_jax.models.layers import DecoderLayer, Linear, layer_norm

Array = jax.Array


def pool_to_grid(features: Array, grid: Sequence[int]) -> Array:
  """Average-pools feature maps onto a grid: (N, h, w, C) -> (N, gh, gw, C).

  Exact block averaging when h, w are multiples of the grid; antialiased resizing otherwise.
  """
  n, h, w, c = features.shape
  gh, gw = grid
  if (h, w) == (gh, gw):
    return features
  if h % gh == 0 and w % gw == 0:
    return features.reshape(n, gh, h // gh, gw, w // gw, c).mean(axis=(2, 4))
  return jax.image.resize(features, (n, gh, gw, c), "linear", antialias=True)


class BEVEncoder(nnx.Module):
  """Images (B, F, V, H, W, 3) and ego status (B, S) -> Z_t (B, Nq + 1, D)."""

  def __init__(
    self,
    backbone: nnx.Module,
    *,
    d_model: int,
    num_heads: int,
    ffn_dim: int,
    num_layers: int,
    num_frames: int,
    num_views: int,
    anchor_grid: Sequence[int],
    bev_grid: Sequence[int],
    status_dim: int,
    rngs: nnx.Rngs,
    dtype=jnp.float32,
  ):
    self.backbone = backbone
    self.anchor_grid = tuple(anchor_grid)
    self.bev_grid = tuple(bev_grid)
    self.num_frames = num_frames
    self.num_views = num_views
    n_anchor = self.anchor_grid[0] * self.anchor_grid[1]
    n_bev = self.bev_grid[0] * self.bev_grid[1]
    init = lambda shape: nnx.Param(0.02 * jax.random.normal(rngs.params(), shape))
    self.feature_proj = Linear(backbone.out_channels, d_model, rngs=rngs, dtype=dtype)
    self.anchor_pos = init((n_anchor, d_model))
    self.view_embed = init((num_views, d_model))
    self.frame_embed = init((num_frames, d_model))
    self.bev_queries = init((n_bev, d_model))
    self.layers = nnx.List(
      [DecoderLayer(d_model, num_heads, ffn_dim, rngs=rngs, dtype=dtype) for _ in range(num_layers)]
    )
    self.norm_out = layer_norm(d_model, rngs)
    self.status_fc1 = Linear(status_dim, d_model, rngs=rngs, dtype=dtype)
    self.status_fc2 = Linear(d_model, d_model, rngs=rngs, dtype=dtype)

  def image_tokens(self, images: Array) -> Array:
    """images: (B, F, V, H, W, Ci) uint8 -> image tokens (B, F * V * A, D), A anchors per view.

    Ci is 3 for camera panoramas, the raster channels for ground-truth BEV rasters.
    """
    b, f, v, h, w, ci = images.shape
    if f > self.num_frames or v != self.num_views:
      raise ValueError(
        f"images have {f} frames and {v} views; the encoder takes at most {self.num_frames} "
        f"frames and exactly {self.num_views} views"
      )
    feats = self.backbone(images.reshape(b * f * v, h, w, ci))
    feats = pool_to_grid(feats, self.anchor_grid)
    tokens = self.feature_proj(feats.reshape(b, f, v, -1, feats.shape[-1]))
    tokens = (
      tokens
      + self.anchor_pos[...]
      + self.view_embed[...][None, None, :, None, :]
      + self.frame_embed[...][None, :f, None, None, :]
    )
    return tokens.reshape(b, f * v * tokens.shape[3], -1)

  def bev_tokens(self, images: Array) -> Array:
    """images: (B, F, V, H, W, Ci) -> BEV tokens (B, Nq, D). F = 1 encodes a single frame."""
    ctx = self.image_tokens(images)
    q = jnp.broadcast_to(self.bev_queries[...], (ctx.shape[0], *self.bev_queries.shape))
    for layer in self.layers:
      q = layer(q, *layer.cross_attn.kv(ctx))
    return self.norm_out(q)

  def status_token(self, status: Array) -> Array:
    """status: (B, S) driving command, velocity, acceleration -> (B, 1, D)."""
    return self.status_fc2(jax.nn.relu(self.status_fc1(status)))[:, None]

  def __call__(self, images: Array, status: Array) -> tuple[Array, Array]:
    """Returns Z_t (B, Nq + 1, D) and the BEV tokens alone (B, Nq, D)."""
    bev = self.bev_tokens(images)
    return jnp.concatenate([bev, self.status_token(status)], axis=1), bev


class BEVSemanticHead(nnx.Module):
  """BEV tokens on their grid -> conv decoder -> class logits (B, Hb, Wb, classes)."""

  def __init__(
    self,
    d_model: int,
    *,
    bev_grid: Sequence[int],
    out_size: Sequence[int],
    num_classes: int,
    rngs: nnx.Rngs,
    min_channels: int = 32,
    dtype=jnp.float32,
  ):
    self.bev_grid = tuple(bev_grid)
    self.out_size = tuple(out_size)
    if len(self.bev_grid) != 2 or len(self.out_size) != 2:
      raise ValueError(f"bev_grid {bev_grid} and out_size {out_size} must be (H, W) pairs")
    if min(self.bev_grid) < 1 or any(
      o < s for s, o in zip(self.bev_grid, self.out_size, strict=True)
    ):
      raise ValueError(
        f"BEV map {out_size} must be at least the token grid {bev_grid} in both axes: the "
        "decoder only upsamples"
      )
    # Each step doubles the map; the last one stops at the exact size (a partial step when the
    # map is not the grid times a power of two).
    sizes, size = [], self.bev_grid
    while size != self.out_size:
      size = tuple(min(2 * s, o) for s, o in zip(size, self.out_size, strict=True))
      sizes.append(size)
    self.sizes = tuple(sizes)
    chans = [d_model]
    for _ in sizes:
      chans.append(max(min_channels, chans[-1] // 2))
    self.convs = nnx.List(
      [
        Conv(chans[i], chans[i + 1], 3, rngs=rngs, use_bias=True, dtype=dtype)
        for i in range(len(sizes))
      ]
    )
    self.classifier = Conv(chans[-1], num_classes, 1, rngs=rngs, use_bias=True, dtype=dtype)

  def __call__(self, bev_tokens: Array) -> Array:
    """bev_tokens: (B, Nq, D) -> logits (B, Hb, Wb, classes)."""
    b, _, d = bev_tokens.shape
    x = bev_tokens.reshape(b, *self.bev_grid, d)
    for size, conv in zip(self.sizes, self.convs, strict=True):
      x = jax.image.resize(x, (b, *size, x.shape[-1]), "bilinear")
      x = jax.nn.relu(conv(x))
    return self.classifier(x)
