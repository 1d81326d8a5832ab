"""The DriveFuture model: BEV encoder, BEV head, trajectory tokenizer, latent dynamics predictor,
future alignment adapter and the future-conditioned DiT planner, as one NNX module.

The module only holds parameters; training (`drivefuture_jax.training.loss`) and sampling
(`drivefuture_jax.diffusion.sampler`) are pure functions that call its methods. `model_from_config`
is the one place that maps a config section to constructor arguments.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.adapter import FutureAlignmentAdapter
from drivefuture_jax.models.backbones import make_backbone
from drivefuture_jax.models.bev_encoder import BEVEncoder, BEVSemanticHead
from drivefuture_jax.models.dit import DiTPlanner
from drivefuture_jax.models.latent_dynamics import LatentDynamicsPredictor
from drivefuture_jax.models.trajectory_tokenizer import TrajectoryTokenizer

Array = jax.Array

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


class DriveFuture(nnx.Module):
  """Future-aware latent world model planner (paper Fig. 2)."""

  def __init__(
    self,
    *,
    backbone: str = "vovnet99",
    backbone_width: int = 32,
    backbone_norm: str = "frozen_bn",
    num_frames: int = 2,
    num_views: int = 2,
    anchor_grid: Sequence[int] = (16, 64),
    bev_grid: Sequence[int] = (8, 8),
    bev_layers: int = 2,
    d_model: int = 256,
    num_heads: int = 8,
    ffn_dim: int = 1024,
    status_dim: int = 8,
    bev_classes: int = 7,
    bev_size: Sequence[int] = (128, 256),
    horizon: int = 8,
    traj_mean: Sequence[float] = (2.9502, 0.0607),
    traj_std: Sequence[float] = (4.5253, 5.0728),
    wm_queries: int = 16,
    wm_layers: int = 4,
    wm_ffn_dim: int = 2048,
    dit_layers: int = 5,
    dit_heads: int = 8,
    action_tokens: str = "single",
    use_wm: bool = True,
    use_wm_to_dit: bool = True,
    use_interact: bool = True,
    dtype=jnp.float32,
    rngs: nnx.Rngs,
  ):
    self.horizon = horizon
    self.use_wm = use_wm
    self.use_wm_to_dit = use_wm and use_wm_to_dit
    self.use_interact = use_wm and use_interact
    net = make_backbone(backbone, rngs=rngs, width=backbone_width, norm=backbone_norm, dtype=dtype)
    self.encoder = BEVEncoder(
      net,
      d_model=d_model,
      num_heads=num_heads,
      ffn_dim=ffn_dim,
      num_layers=bev_layers,
      num_frames=num_frames,
      num_views=num_views,
      anchor_grid=anchor_grid,
      bev_grid=bev_grid,
      status_dim=status_dim,
      rngs=rngs,
      dtype=dtype,
    )
    self.bev_head = BEVSemanticHead(
      d_model, bev_grid=bev_grid, out_size=bev_size, num_classes=bev_classes, rngs=rngs, dtype=dtype
    )
    self.tokenizer = TrajectoryTokenizer(
      d_model, horizon=horizon, traj_mean=traj_mean, traj_std=traj_std, rngs=rngs, dtype=dtype
    )
    if use_wm:
      self.world_model = LatentDynamicsPredictor(
        d_model,
        num_queries=wm_queries,
        num_layers=wm_layers,
        num_heads=num_heads,
        ffn_dim=wm_ffn_dim,
        rngs=rngs,
        dtype=dtype,
      )
    if self.use_interact:
      self.adapter = FutureAlignmentAdapter(d_model, num_heads, rngs=rngs, dtype=dtype)
    self.planner = DiTPlanner(
      d_model,
      num_layers=dit_layers,
      num_heads=dit_heads,
      ffn_dim=ffn_dim,
      horizon=horizon,
      action_tokens=action_tokens,
      use_future=self.use_wm_to_dit,
      rngs=rngs,
      dtype=dtype,
    )

  @property
  def traj_mean(self) -> tuple[float, float]:
    return self.tokenizer.traj_mean

  @property
  def traj_std(self) -> tuple[float, float]:
    return self.tokenizer.traj_std

  def encode(self, images: Array, status: Array) -> tuple[Array, Array]:
    """Current scene latent and BEV semantic logits.

    Args:
      images: (B, F, V, H, W, 3) uint8, frames ordered (t, t - 0.5 s).
      status: (B, 8) driving command one-hot, velocity, acceleration.

    Returns:
      Z_t (B, N, D) and BEV logits (B, Hb, Wb, classes).
    """
    z_t, bev = self.encoder(images, status)
    return z_t, self.bev_head(bev)

  def encode_future(self, future_images: Array) -> Array:
    """Future BEV tokens Z_{t+T} from the future frame's panoramas (B, V, H, W, 3) -> (B, Nq, D).

    Not stop-gradient here: the loss applies `jax.lax.stop_gradient` to the result.
    """
    return self.encoder.bev_tokens(future_images[:, None])


def model_kwargs_from_config(model_config) -> dict:
  """Constructor arguments of `DriveFuture` from a config's `model` section.

  Every keyword of `DriveFuture.__init__` present in the section is passed (sequences as
  tuples, `dtype` by name); keywords the section lacks keep their defaults.
  """
  kwargs = {}
  for name in inspect.signature(DriveFuture.__init__).parameters:
    if name in ("self", "rngs") or name not in model_config:
      continue
    value = model_config[name]
    if name == "dtype":
      if value not in DTYPES:
        raise ValueError(f"model.dtype must be one of {sorted(DTYPES)}, got {value!r}")
      value = DTYPES[value]
    elif isinstance(value, list | tuple):
      value = tuple(value)
    kwargs[name] = value
  return kwargs


def build_model(*, seed: int = 0, **kwargs) -> DriveFuture:
  """Builds `DriveFuture(**kwargs)` with its initialisers compiled as one XLA program.

  Eager initialisation dispatches every random initialiser separately (seconds per new shape on
  CPU); tracing the constructor once under `jax.jit` costs one compilation instead, and the
  RngBitGenerator-based key (`unsafe_rbg`) compiles several times faster than threefry for the
  hundreds of initialisers. Initial values depend on the seed (and may differ across backends).
  """
  make = lambda: DriveFuture(**kwargs, rngs=nnx.Rngs(jax.random.key(seed, impl="unsafe_rbg")))
  graphdef, _ = nnx.split(nnx.eval_shape(make))
  params = jax.jit(lambda: nnx.split(make())[1])()
  return nnx.merge(graphdef, params)


def model_from_config(model_config, *, seed: int = 0) -> DriveFuture:
  """Builds the model described by a config's `model` section."""
  return build_model(seed=seed, **model_kwargs_from_config(model_config))
