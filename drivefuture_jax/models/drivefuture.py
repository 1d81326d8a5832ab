"""The DriveFuture model: BEV encoder, BEV head, trajectory tokenizer, latent dynamics predictor,
future alignment adapter and the future-conditioned DiT planner, as one NNX module.

The module only holds parameters; training (`drivefuture_jax.training.loss`) and sampling
(`drivefuture_jax.diffusion.sampler`) are pure functions that call its methods. Its keyword
arguments are the paper's sizes and switches (`drivefuture_jax.runs.build.model_kwargs` maps a
config's `model` section onto them).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax import paper
from drivefuture_jax.models.adapter import FutureAlignmentAdapter
from drivefuture_jax.models.backbones import RasterStem, make_backbone
from drivefuture_jax.models.bev_encoder import BEVEncoder, BEVSemanticHead
from drivefuture_jax.models.dit import DiTPlanner
from drivefuture_jax.models.latent_dynamics import LatentDynamicsPredictor
from drivefuture_jax.models.layers import compiled_initialiser
from drivefuture_jax.models.trajectory_tokenizer import TrajectoryTokenizer

Array = jax.Array


PERCEPTIONS = ("camera", "bev_raster")


class DriveFuture(nnx.Module):
  """Future-aware latent world model planner (paper Fig. 2).

  `perception="camera"` is the paper's model. `"bev_raster"` (privileged perception, for
  analysis: planning separated from perception, as rasterised-input planners do) replaces the
  image backbone by a conv stem over ground-truth BEV rasters of `raster_channels` channels
  (one frame and one view; the history is in the raster's channels); everything after the BEV
  tokens is unchanged.
  """

  def __init__(
    self,
    *,
    perception: str = "camera",
    raster_channels: int | None = None,
    backbone: str = paper.BACKBONE,
    backbone_width: int = 32,
    backbone_norm: str = "frozen_bn",
    num_frames: int = paper.NUM_FRAMES,
    num_views: int = paper.NUM_VIEWS,
    anchor_grid: Sequence[int] = paper.ANCHOR_GRID,
    bev_grid: Sequence[int] = paper.BEV_GRID,
    bev_layers: int = paper.BEV_LAYERS,
    d_model: int = paper.D_MODEL,
    num_heads: int = paper.NUM_HEADS,
    ffn_dim: int = paper.FFN_DIM,
    status_dim: int = paper.STATUS_DIM,
    bev_classes: int = paper.BEV_CLASSES,
    bev_size: Sequence[int] = paper.BEV_SIZE,
    horizon: int = paper.HORIZON,
    traj_mean: Sequence[float] = paper.NAVTRAIN_TRAJ_MEAN,
    traj_std: Sequence[float] = paper.NAVTRAIN_TRAJ_STD,
    wm_queries: int = paper.WM_QUERIES,
    wm_layers: int = paper.WM_LAYERS,
    wm_ffn_dim: int = paper.WM_FFN_DIM,
    dit_layers: int = paper.DIT_LAYERS,
    dit_heads: int = paper.DIT_HEADS,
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
    self.perception = perception
    if perception == "camera":
      net = make_backbone(
        backbone, rngs=rngs, width=backbone_width, norm=backbone_norm, dtype=dtype
      )
    elif perception == "bev_raster":
      if not raster_channels:
        raise ValueError("perception='bev_raster' needs raster_channels (the raster's channels)")
      if num_frames != 1 or num_views != 1:
        raise ValueError(
          f"perception='bev_raster' encodes one frame of one view (the history is in the "
          f"raster's channels); got num_frames={num_frames}, num_views={num_views}"
        )
      net = RasterStem(
        in_channels=raster_channels,
        width=backbone_width,
        norm=backbone_norm,
        dtype=dtype,
        rngs=rngs,
      )
    else:
      raise ValueError(f"perception must be one of {PERCEPTIONS}, got {perception!r}")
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
      images: (B, F, V, H, W, 3) uint8, frames ordered (t, t - 0.5 s); for `bev_raster`
        (B, 1, 1, Hr, Wr, C) rasters.
      status: (B, 8) driving command one-hot, velocity, acceleration.

    Returns:
      Z_t (B, N, D) and BEV logits (B, Hb, Wb, classes).
    """
    z_t, bev = self.encoder(images, status)
    return z_t, self.bev_head(bev)

  def encode_future(self, future_images: Array) -> Array:
    """Future BEV tokens Z_{t+T} from the future frame's panoramas (B, V, H, W, 3) (or raster
    (B, 1, Hr, Wr, C)) -> (B, Nq, D).

    Not stop-gradient here: the loss applies `jax.lax.stop_gradient` to the result.
    """
    return self.encoder.bev_tokens(future_images[:, None])


def build_model(*, seed: int = 0, **kwargs) -> DriveFuture:
  """Builds `DriveFuture(**kwargs)` with its initialisers compiled as one XLA program
  (`layers.compiled_initialiser`), kept per set of arguments: building the same model again in a
  process (another seed, a resumed run, an evaluation after training) runs it without tracing.
  Initial values depend on the seed (and may differ across backends).
  """
  graphdef, _, init = _programs(kwargs)
  return nnx.merge(graphdef, init(jnp.asarray(seed, jnp.uint32)))


def abstract_model(**kwargs) -> tuple[nnx.GraphDef, nnx.State]:
  """(graphdef, parameter shapes and dtypes) of `DriveFuture(**kwargs)`, nothing initialised:
  the target a checkpoint restores into, or a model to trace with `jax.eval_shape`."""
  graphdef, abstract, _ = _programs(kwargs)
  return graphdef, jax.tree.map(lambda x: x, abstract)  # a fresh State: callers may edit it


def _programs(kwargs: dict) -> tuple[nnx.GraphDef, nnx.State, Callable]:
  try:
    key = tuple(sorted(kwargs.items()))
    hash(key)
  except TypeError:  # an unhashable argument (a list): trace without keeping the result
    return _initialiser.__wrapped__(tuple(kwargs.items()))
  return _initialiser(key)


@functools.lru_cache(maxsize=16)
def _initialiser(items: tuple) -> tuple[nnx.GraphDef, nnx.State, Callable]:
  """`compiled_initialiser` of `DriveFuture(**dict(items))`."""
  return compiled_initialiser(lambda rngs: DriveFuture(**dict(items), rngs=rngs))
