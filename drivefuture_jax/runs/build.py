"""Config sections to the library's typed objects: the one place that reads a ConfigDict's fields.

Each function maps one section of a `get_config()` config (configs/navtrain.py) to the frozen
settings a library layer takes:

  model      -> `model_kwargs` (DriveFuture's keyword arguments), `build_model`,
                `backbone_weights` (the pretrained trunk file and its format)
  diffusion  -> `diffusion_schedule` (DDPMSchedule)
  sampler    -> `sampler_config` (SamplerConfig with its PFGSchedule and Stepper)
  train      -> `loss_config` (LossConfig), `train_settings` (TrainSettings, OptimizerSettings)
  model+data -> `feature_settings` (FeatureSettings, what the feature cache holds)

`record` is the JSON-ready copy of a config that a run keeps in config.json.
"""

from __future__ import annotations

import json
from typing import Any

import jax.numpy as jnp
import ml_collections

from drivefuture_jax.data.features import PERCEPTIONS, RASTER_CHANNELS, FeatureSettings
from drivefuture_jax.diffusion.guidance import PFGSchedule
from drivefuture_jax.diffusion.sampler import SamplerConfig, stepper_from_name
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models import drivefuture, pretrained
from drivefuture_jax.training.loop import TrainSettings
from drivefuture_jax.training.loss import LossConfig, check_future_supervision
from drivefuture_jax.training.optimizer import OptimizerSettings

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def record(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The config as JSON-ready data (tuples as lists), as config.json keeps it."""
  return json.loads(config.to_json_best_effort(sort_keys=True))


def model_kwargs(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """`DriveFuture`'s keyword arguments from the `model` section."""
  m = config.model
  if m.dtype not in DTYPES:
    raise ValueError(f"model.dtype must be one of {sorted(DTYPES)}, got {m.dtype!r}")
  perception = perception_of(config)
  if perception == "bev_raster":
    # One frame of one view: the raster carries the history in its channels.
    sensor = dict(
      raster_channels=len(RASTER_CHANNELS),
      num_frames=1,
      num_views=1,
      anchor_grid=tuple(m.raster_anchor_grid),
    )
  else:
    sensor = dict(
      raster_channels=None,
      num_frames=int(m.num_frames),
      num_views=int(m.num_views),
      anchor_grid=tuple(m.anchor_grid),
    )
  return dict(
    perception=perception,
    **sensor,
    backbone=m.backbone,
    backbone_width=int(m.backbone_width),
    backbone_norm=m.backbone_norm,
    bev_grid=tuple(m.bev_grid),
    bev_layers=int(m.bev_layers),
    d_model=int(m.d_model),
    num_heads=int(m.num_heads),
    ffn_dim=int(m.ffn_dim),
    status_dim=int(m.status_dim),
    bev_classes=int(m.bev_classes),
    bev_size=tuple(m.bev_size),
    horizon=int(m.horizon),
    traj_mean=tuple(float(v) for v in m.traj_mean),
    traj_std=tuple(float(v) for v in m.traj_std),
    wm_queries=int(m.wm_queries),
    wm_layers=int(m.wm_layers),
    wm_ffn_dim=int(m.wm_ffn_dim),
    dit_layers=int(m.dit_layers),
    dit_heads=int(m.dit_heads),
    action_tokens=m.action_tokens,
    use_wm=bool(m.use_wm),
    use_wm_to_dit=bool(m.use_wm_to_dit),
    use_interact=bool(m.use_interact),
    dtype=DTYPES[m.dtype],
  )


def perception_of(config: ml_collections.ConfigDict) -> str:
  """`model.perception` ("camera" for a run recorded before the field existed), checked."""
  perception = config.model.get("perception", "camera")
  if perception not in PERCEPTIONS:
    raise ValueError(f"model.perception must be one of {PERCEPTIONS}, got {perception!r}")
  return perception


def backbone_weights(config: ml_collections.ConfigDict) -> tuple[str, str] | None:
  """(path, format) of `model.backbone_weights`, None when it is "" (or an older config's)."""
  path = config.model.get("backbone_weights", "")
  if not path:
    return None
  if perception_of(config) == "bev_raster":
    raise ValueError(
      f"model.backbone_weights={path!r} loads a camera trunk, but model.perception='bev_raster' "
      "has a raster stem and no camera backbone: drop model.backbone_weights"
    )
  fmt = config.model.get("backbone_weights_format", "auto")
  if fmt not in pretrained.FORMATS:
    raise ValueError(
      f"model.backbone_weights_format must be one of {pretrained.FORMATS}, got {fmt!r}"
    )
  return str(path), fmt


def build_model(config: ml_collections.ConfigDict, *, seed: int | None = None):
  """The initialised model of the `model` section (seed: default `config.seed`)."""
  return drivefuture.build_model(seed=config.seed if seed is None else seed, **model_kwargs(config))


def abstract_model(config: ml_collections.ConfigDict) -> tuple[Any, Any]:
  """(graphdef, abstract params) of the `model` section's model, without initialising it."""
  return drivefuture.abstract_model(**model_kwargs(config))


def diffusion_schedule(config: ml_collections.ConfigDict) -> DDPMSchedule:
  """The DDPM schedule of the `diffusion` section."""
  d = config.diffusion
  return DDPMSchedule(
    num_train_timesteps=int(d.num_train_timesteps),
    beta_schedule=d.beta_schedule,
    clip_sample=bool(d.clip_sample),
    clip_range=float(d.clip_range),
  )


def guidance_schedule(config: ml_collections.ConfigDict) -> PFGSchedule:
  """PFG's weight schedule from the `sampler` section."""
  s = config.sampler
  return PFGSchedule(w_kin_max=s.w_kin_max, rho=s.rho, w_tw_max=s.w_tw_max, nu=s.nu)


SELECTIONS = ("medoid", "mean", "scorer")


def sampler_config(config: ml_collections.ConfigDict) -> SamplerConfig:
  """The sampler's settings from the `sampler` section."""
  s = config.sampler
  if s.selection not in SELECTIONS:
    raise ValueError(f"sampler.selection must be one of {SELECTIONS}, got {s.selection!r}")
  return SamplerConfig(
    num_proposals=int(s.num_proposals),
    num_steps=int(s.num_steps),
    stepper=stepper_from_name(s.method),
    use_dspcfg=bool(s.use_dspcfg),
    use_kinematic_extrap=bool(s.use_kinematic_extrap),
    guidance=guidance_schedule(config),
    # The sampler selects the medoid or the mean; with selection="scorer" it gives the medoid
    # and evaluation re-selects with the scorer run (`runs.evaluation.scorer_selection`).
    selection="medoid" if s.selection == "scorer" else s.selection,
  )


def loss_config(config: ml_collections.ConfigDict) -> LossConfig:
  """The objective's settings from the `train` section, checked against the model's switches."""
  t, m = config.train, config.model
  check_future_supervision(
    use_wm=bool(m.use_wm),
    use_wm_to_dit=bool(m.use_wm_to_dit),
    use_interact=bool(m.use_interact),
    future_supervision=t.future_supervision,
  )
  return LossConfig(
    p_gt=t.p_gt,
    p_kin=t.p_kin,
    p_null=t.p_null,
    lambda_plan=t.lambda_plan,
    lambda_bev=t.lambda_bev,
    future_supervision=t.future_supervision,
    lambda_future=float(t.lambda_future),
    noise_samples=int(t.noise_samples),
  )


def optimizer_settings(config: ml_collections.ConfigDict) -> OptimizerSettings:
  """The optimizer from the `train` section."""
  t = config.train
  return OptimizerSettings(
    learning_rate=float(t.learning_rate),
    name=t.optimizer,
    grad_clip=float(t.grad_clip),
    grad_accum=int(t.grad_accum),
    warmup_steps=int(t.warmup_steps),
    cosine_decay=bool(t.cosine_decay),
  )


def train_settings(config: ml_collections.ConfigDict) -> TrainSettings:
  """The loop's settings from the `train` section (and the run's seed)."""
  t = config.train
  return TrainSettings(
    epochs=t.epochs,
    batch_size=int(t.batch_size),
    optimizer=optimizer_settings(config),
    latent_align_beta=float(t.latent_align_beta),
    latent_align_e0=float(t.latent_align_e0),
    force_alpha_one=bool(t.force_alpha_one),
    ema_decay=float(t.ema_decay),
    seed=int(config.seed),
    log_every=int(t.log_every),
    checkpoint_every_epochs=int(t.checkpoint_every_epochs),
    checkpoint_keep=int(t.checkpoint_keep),
    wandb_project=t.wandb_project,
    val_every_epochs=int(t.val_every_epochs),
  )


def feature_settings(config: ml_collections.ConfigDict) -> FeatureSettings:
  """What the feature cache holds: image and BEV sizes of `model`, the `data` feature fields."""
  m, d = config.model, config.data
  raster = {}
  if perception_of(config) == "bev_raster":
    raster = dict(
      perception="bev_raster",
      raster_size=tuple(d.raster_size),
      raster_pixel_size=float(d.raster_pixel_size),
      raster_x_min=float(d.raster_x_min),
    )
  return FeatureSettings(
    **raster,
    image_size=tuple(m.image_size),
    bev_size=tuple(m.bev_size),
    future_frame_offset=int(m.future_frame_offset),
    num_poses=int(m.horizon),
    crop_top_bottom=d.crop_top_bottom,
    crop_sides=d.crop_sides,
    bev_pixel_size=d.bev_pixel_size,
    num_agents=d.num_agents,
    jpeg_quality=d.jpeg_quality,
    allow_missing_history=d.allow_missing_history,
  )
