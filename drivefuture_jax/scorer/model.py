"""The GTRS-Dense trajectory scorer as an NNX module (NVlabs/GTRS `HydraModel` + `HydraTrajHead`).

Scene: the current frame's panoramas go through an image backbone, are pooled onto the anchor
grid and projected to width D with anchor, view and frame embeddings (the planner's
`BEVEncoder.image_tokens`); GTRS cross-attends these image tokens directly (`context="image"`).
`context="bev"` runs the encoder's BEV queries over them as the planner does and cross-attends
the BEV tokens instead (fewer keys). Ego status (command, velocity, acceleration) is one linear
map to D, added to every candidate's output, as GTRS adds its `_status_encoding`.

Candidates: each trajectory (40 poses x (x, y, heading), flattened) is embedded by a two-layer
MLP; one transformer encoder layer of self-attention runs over all candidates (scene-independent,
so a shared vocabulary is embedded once per call, not once per scene); then `num_layers` decoder
layers (self-attention over the candidates, cross-attention to the scene tokens, FFN; GTRS's
`nn.TransformerDecoder`, 3 layers, 8 heads, FFN 1024). One MLP head per PDM sub-metric (`METRICS`)
and a deeper imitation head give (B, K) logits each.

Encoder choice: the scorer has its own parameters, built from the planner's classes
(`make_backbone`, `BEVEncoder`), rather than sharing the planner's tokens. (1) The scorer must
rank the proposals of any planner checkpoint: trained on its own, one scorer (and its targets)
serves every planner run and ablation, as GTRS's scorer served its DP proposals; tokens of the
planner would tie each scorer to one planner checkpoint, and a retrained planner would silently
invalidate it. (2) The planner's tokens are trained for diffusion and BEV semantics; the
sub-scores (collisions, drivable area, traffic lights) want features trained for them, and the
GTRS recipe trains the backbone with the scorer's loss. (3) Training stays a separate, simple
job that needs no planner checkpoint. The cost is one more backbone pass per scene at inference,
small beside the planner's 100 proposals x denoising steps. Sharing remains possible without a
change here: `score(context, candidates)` takes any `SceneContext` of (B, N, D) tokens.

Self-attention over K = 16,384 candidates would need a K x K weight matrix per head and scene,
and cross-attention to 2,048 image tokens a K x 2,048 one (12 GB per layer at batch 22 and
K = 8,192); both run in query blocks of `attention_block`, each block recomputed in the backward
pass, so memory grows with block x keys, not K x keys. With `remat` each candidate layer and
head is recomputed in the backward pass as well: at batch 22, K = 8,192 and 2,048 image tokens
the candidate stack's gradient compiles (XLA, CPU) to 33 GiB of temporaries, 139 GiB without
either (backbone not counted).

Shapes by name: B scenes, K candidates, T10 = 40 poses, N scene tokens, D width, H heads.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Literal

import flax.struct
import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.backbones import make_backbone
from drivefuture_jax.models.bev_encoder import BEVEncoder
from drivefuture_jax.models.layers import (
  FeedForward,
  Linear,
  MultiHeadAttention,
  compiled_initialiser,
  dot_product_attention,
  layer_norm,
)
from drivefuture_jax.scorer import IMITATION, METRICS

Array = jax.Array
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScorerModelConfig:
  """Sizes of the scorer (defaults: GTRS-Dense with the planner's V2-99 backbone).

  Attributes:
    backbone: "vovnet99", "resnet34" or "tiny" (`models.backbones.make_backbone`).
    backbone_width: first-layer width of "tiny".
    backbone_norm: "frozen_bn" or "group_norm".
    num_frames: input frames (1: the current frame, as GTRS; 2 adds t - 0.5 s).
    num_views: panoramas per frame (2: front and rear, as the feature cache stores them).
    anchor_grid: (rows, cols) the image features are pooled to, per view.
    context: "image" (cross-attend the image tokens, as GTRS) or "bev" (the BEV tokens).
    bev_grid: BEV queries (for context "bev").
    bev_layers: BEV query decoder layers (for context "bev").
    d_model: D.
    num_heads: attention heads.
    ffn_dim: FFN width of the decoder layers and hidden width of the embedding and heads.
    num_layers: decoder layers.
    decoder_self_attention: decoder layers attend over the candidates too (as torch's
      `TransformerDecoderLayer` in GTRS).
    num_poses: T10, poses per candidate.
    status_dim: ego status width.
    attention_block: queries per block of the candidates' attention (0: one block).
    remat: recompute each candidate layer and head in the backward pass instead of keeping
      their (B, K, ffn_dim) activations.
    dtype: compute dtype name ("float32" or "bfloat16"); parameters are float32.
  """

  backbone: str = "vovnet99"
  backbone_width: int = 32
  backbone_norm: str = "frozen_bn"
  num_frames: int = 1
  num_views: int = 2
  anchor_grid: tuple[int, int] = (16, 64)
  context: Literal["image", "bev"] = "image"
  bev_grid: tuple[int, int] = (8, 8)
  bev_layers: int = 2
  d_model: int = 256
  num_heads: int = 8
  ffn_dim: int = 1024
  num_layers: int = 3
  decoder_self_attention: bool = True
  num_poses: int = 40
  status_dim: int = 8
  attention_block: int = 1024
  remat: bool = True
  dtype: str = "bfloat16"

  def __post_init__(self):
    for name in ("anchor_grid", "bev_grid"):
      object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
    if self.context not in ("image", "bev"):
      raise ValueError(f"scorer context must be 'image' or 'bev', got {self.context!r}")
    if self.dtype not in DTYPES:
      raise ValueError(f"scorer dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
    if self.d_model % self.num_heads:
      raise ValueError(f"d_model={self.d_model} is not divisible by num_heads={self.num_heads}")
    for name in ("num_frames", "num_views", "d_model", "ffn_dim", "num_layers", "num_poses"):
      if int(getattr(self, name)) < 1:
        raise ValueError(f"ScorerModelConfig.{name} must be >= 1, got {getattr(self, name)}")
    if self.attention_block < 0:
      raise ValueError(f"attention_block must be >= 0, got {self.attention_block}")


@flax.struct.dataclass
class SceneContext:
  """What the candidates attend to.

  Attributes:
    tokens: (B, N, D) scene tokens (image or BEV tokens).
    status: (B, D) ego-status encoding, added to every candidate's output.
  """

  tokens: Array
  status: Array


def blockwise_attention(q: Array, k: Array, v: Array, *, block: int, dtype=jnp.float32) -> Array:
  """Softmax attention in blocks of `block` queries, each recomputed in the backward pass.

  Args:
    q: (G, Q, H, Dh) queries; k, v: (G, M, H, Dh).
    block: queries per block (0 or >= Q: a single block).
    dtype: matmul compute dtype.

  Returns:
    (G, Q, H, Dh) float32, equal to `layers.dot_product_attention(q, k, v)`.
  """
  g, nq = q.shape[:2]
  if block <= 0 or nq <= block:
    return dot_product_attention(q, k, v, dtype)
  n = -(-nq // block)
  qp = jnp.pad(q, ((0, 0), (0, n * block - nq), (0, 0), (0, 0)))
  qb = jnp.moveaxis(qp.reshape(g, n, block, *q.shape[2:]), 1, 0)
  attend = jax.checkpoint(lambda qi: dot_product_attention(qi, k, v, dtype))
  out = jax.lax.map(attend, qb)
  return jnp.moveaxis(out, 0, 1).reshape(g, n * block, *q.shape[2:])[:, :nq]


def _call(module: nnx.Module, remat: bool, *args):
  """module(*args), recomputed in the backward pass when `remat` (modules hold only params)."""
  if not remat:
    return module(*args)
  graphdef, state = nnx.split(module)
  return jax.checkpoint(lambda st, *a: nnx.merge(graphdef, st)(*a))(state, *args)


def _heads(x: Array, num_heads: int) -> Array:
  return x.reshape(*x.shape[:-1], num_heads, x.shape[-1] // num_heads)


def candidate_attention(attn: MultiHeadAttention, x: Array, k: Array, v: Array, block: int):
  """Candidates x (G, K, D) attending keys/values (G, M, H, Dh) of `attn`, in query blocks."""
  q = _heads(attn.query(x), attn.num_heads)
  out = blockwise_attention(q, k, v, block=block, dtype=attn.dtype)
  return attn.out(out.reshape(*out.shape[:-2], -1))


def candidate_self_attention(attn: MultiHeadAttention, x: Array, block: int) -> Array:
  """Self-attention of a `MultiHeadAttention` over candidates x (G, K, D), in query blocks."""
  return candidate_attention(attn, x, *attn.kv(x), block)


class CandidateEncoderLayer(nnx.Module):
  """Pre-LN self-attention + FFN over all candidates (GTRS's `MemoryEffTransformer`)."""

  def __init__(self, d_model: int, num_heads: int, *, block: int, rngs: nnx.Rngs, dtype):
    self.block = block
    self.norm_attn = layer_norm(d_model, rngs)
    self.attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.norm_ffn = layer_norm(d_model, rngs)
    self.ffn = FeedForward(d_model, 4 * d_model, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array) -> Array:
    """x: (G, K, D) -> (G, K, D)."""
    x = x + candidate_self_attention(self.attn, self.norm_attn(x), self.block)
    return x + self.ffn(self.norm_ffn(x))


class CandidateDecoderLayer(nnx.Module):
  """Pre-LN decoder layer over candidates: [self-attention], cross-attention to the scene, FFN.

  The same structure as `layers.DecoderLayer`, with both attentions in query blocks (K is large)
  and the self-attention optional.
  """

  def __init__(
    self,
    d_model: int,
    num_heads: int,
    ffn_dim: int,
    *,
    self_attention: bool,
    block: int,
    rngs: nnx.Rngs,
    dtype,
  ):
    self.block = block
    self.self_attention = self_attention
    if self_attention:
      self.norm_self = layer_norm(d_model, rngs)
      self.self_attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.norm_cross = layer_norm(d_model, rngs)
    self.cross_attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.norm_ffn = layer_norm(d_model, rngs)
    self.ffn = FeedForward(d_model, ffn_dim, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array, k: Array, v: Array) -> Array:
    """x: (B, K, D); scene keys/values (B, N, H, Dh) -> (B, K, D)."""
    if self.self_attention:
      x = x + candidate_self_attention(self.self_attn, self.norm_self(x), self.block)
    x = x + candidate_attention(self.cross_attn, self.norm_cross(x), k, v, self.block)
    return x + self.ffn(self.norm_ffn(x))


class MLPHead(nnx.Module):
  """D -> hidden (ReLU) x depth -> 1 logit."""

  def __init__(self, d_model: int, hidden: int, depth: int, *, rngs: nnx.Rngs, dtype):
    widths = [d_model] + [hidden] * depth
    self.hidden = nnx.List(
      [Linear(a, b, rngs=rngs, dtype=dtype) for a, b in zip(widths[:-1], widths[1:], strict=True)]
    )
    self.out = Linear(hidden, 1, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array) -> Array:
    """x: (..., D) -> (...,) logits."""
    for layer in self.hidden:
      x = jax.nn.relu(layer(x))
    return self.out(x)[..., 0]


class ScorerHeads(nnx.Module):
  """One MLP head per sub-metric (one hidden layer) and the imitation head (two), as GTRS."""

  def __init__(self, d_model: int, hidden: int, *, rngs: nnx.Rngs, dtype):
    self.metrics = nnx.Dict(
      {k: MLPHead(d_model, hidden, 1, rngs=rngs, dtype=dtype) for k in METRICS}
    )
    self.imitation = MLPHead(d_model, hidden, 2, rngs=rngs, dtype=dtype)

  def __call__(self, x: Array, *, remat: bool = False) -> dict[str, Array]:
    """x: (B, K, D) -> `METRICS` and `IMITATION` logits (B, K).

    With `remat` each head is recomputed on its own in the backward pass, so only one head's
    (B, K, hidden) activations are alive at a time (8 of them are 13 GiB at GTRS sizes).
    """
    out = {k: _call(self.metrics[k], remat, x) for k in METRICS}
    out[IMITATION] = _call(self.imitation, remat, x)
    return out


class ScorerModel(nnx.Module):
  """Images, ego status and candidate trajectories -> per-metric and imitation logits (B, K)."""

  def __init__(self, config: ScorerModelConfig, *, rngs: nnx.Rngs):
    c = self.config = config
    dtype = DTYPES[c.dtype]
    backbone = make_backbone(
      c.backbone, rngs=rngs, width=c.backbone_width, norm=c.backbone_norm, dtype=dtype
    )
    self.encoder = BEVEncoder(
      backbone,
      d_model=c.d_model,
      num_heads=c.num_heads,
      ffn_dim=c.ffn_dim,
      num_layers=c.bev_layers if c.context == "bev" else 0,
      num_frames=c.num_frames,
      num_views=c.num_views,
      anchor_grid=c.anchor_grid,
      bev_grid=c.bev_grid if c.context == "bev" else (1, 1),
      status_dim=c.status_dim,
      rngs=rngs,
      dtype=dtype,
    )
    self.status_proj = Linear(c.status_dim, c.d_model, rngs=rngs, dtype=dtype)
    self.traj_fc1 = Linear(c.num_poses * 3, c.ffn_dim, rngs=rngs, dtype=dtype)
    self.traj_fc2 = Linear(c.ffn_dim, c.d_model, rngs=rngs, dtype=dtype)
    self.candidate_encoder = CandidateEncoderLayer(
      c.d_model, c.num_heads, block=c.attention_block, rngs=rngs, dtype=dtype
    )
    self.layers = nnx.List(
      [
        CandidateDecoderLayer(
          c.d_model,
          c.num_heads,
          c.ffn_dim,
          self_attention=c.decoder_self_attention,
          block=c.attention_block,
          rngs=rngs,
          dtype=dtype,
        )
        for _ in range(c.num_layers)
      ]
    )
    self.heads = ScorerHeads(c.d_model, c.ffn_dim, rngs=rngs, dtype=dtype)

  def encode(self, images: Array, status: Array) -> SceneContext:
    """Scene tokens and status encoding.

    Args:
      images: (B, F, V, H, W, 3) uint8, frames ordered (t, t - 0.5 s); the first
        `config.num_frames` are used.
      status: (B, 8) driving command one-hot, velocity, acceleration.

    Returns:
      The context the candidates attend to.
    """
    images = images[:, : self.config.num_frames]
    if self.config.context == "bev":
      tokens = self.encoder.bev_tokens(images)
    else:
      tokens = self.encoder.image_tokens(images)
    return SceneContext(tokens=tokens, status=self.status_proj(status))

  def embed(self, candidates: Array) -> Array:
    """candidates: (..., K, T10, 3) -> embedded and self-attended (..., K, D).

    Leading axes other than one batch axis are not supported: pass (K, T10, 3) for a set shared
    by every scene or (B, K, T10, 3).
    """
    flat = candidates.reshape(*candidates.shape[:-2], -1).astype(jnp.float32)
    x = self.traj_fc2(jax.nn.relu(self.traj_fc1(flat)))
    shared = x.ndim == 2
    x = _call(self.candidate_encoder, self.config.remat, x[None] if shared else x)
    return x[0] if shared else x

  def score(self, context: SceneContext, candidates: Array) -> dict[str, Array]:
    """Logits of every candidate in every scene.

    Args:
      context: `encode` output (B scenes).
      candidates: (K, T10, 3) shared by all scenes, or (B, K, T10, 3); local poses at 10 Hz.

    Returns:
      `METRICS` and `IMITATION` -> (B, K) float32 logits.
    """
    b = context.tokens.shape[0]
    self._check_candidates(candidates)
    x = self.embed(candidates)
    x = jnp.broadcast_to(x, (b, *x.shape[-2:]))
    for layer in self.layers:
      x = _call(layer, self.config.remat, x, *layer.cross_attn.kv(context.tokens))
    x = x + context.status[:, None, :]
    return self.heads(x, remat=self.config.remat)

  def _check_candidates(self, candidates: Array) -> None:
    if candidates.ndim not in (3, 4) or candidates.shape[-2:] != (self.config.num_poses, 3):
      raise ValueError(
        f"candidates must be (K, {self.config.num_poses}, 3) or (B, K, {self.config.num_poses}, "
        f"3) poses at 10 Hz, got {candidates.shape}; resample 2 Hz proposals with "
        "scorer.select.interpolate_to_10hz"
      )

  def __call__(self, images: Array, status: Array, candidates: Array) -> dict[str, Array]:
    """`score(encode(images, status), candidates)`: (B, K) logits per metric and imitation."""
    self._check_candidates(candidates)
    return self.score(self.encode(images, status), candidates)


def build_scorer(config: ScorerModelConfig, *, seed: int = 0) -> ScorerModel:
  """Builds the scorer with its initialisers compiled as one XLA program, the seed an argument
  and the program kept per config (as `build_model`)."""
  graphdef, _, init = _initialiser(config)
  return nnx.merge(graphdef, init(jnp.asarray(seed, jnp.uint32)))


def abstract_scorer(config: ScorerModelConfig) -> tuple[nnx.GraphDef, nnx.State]:
  """(graphdef, parameter shapes and dtypes) of the scorer, nothing initialised."""
  graphdef, abstract, _ = _initialiser(config)
  return graphdef, jax.tree.map(lambda x: x, abstract)  # a fresh State: callers may edit it


@functools.lru_cache(maxsize=8)
def _initialiser(config: ScorerModelConfig) -> tuple[nnx.GraphDef, nnx.State, Callable]:
  return compiled_initialiser(lambda rngs: ScorerModel(config, rngs=rngs))


def num_params(model: nnx.Module) -> int:
  """Parameter count."""
  return sum(int(x.size) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
