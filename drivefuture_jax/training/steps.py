"""The jitted training step: a pure function `train_step(state, batch) -> (state, metrics)`."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from drivefuture_jax import paper
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.adapter import latent_align_alpha
from drivefuture_jax.training.loss import Batch, LossConfig, drivefuture_loss
from drivefuture_jax.training.state import TrainState


@dataclasses.dataclass(frozen=True, kw_only=True)
class StepConfig:
  """Static settings of the training step.

  Attributes:
    steps_per_epoch: micro-steps per epoch, for LatentAlign's fractional epoch.
    total_epochs: E of alpha(e).
    latent_align_beta, latent_align_e0: alpha(e) = 1 - sigmoid(beta (e - e0 E)).
    force_alpha_one: ablation switch.
    ema_decay: 0 disables EMA; it is updated once per optimizer update.
    grad_accum: micro-steps per optimizer update (for the learning-rate metric).
  """

  steps_per_epoch: int
  total_epochs: float
  latent_align_beta: float = paper.LATENT_ALIGN_BETA
  latent_align_e0: float = paper.LATENT_ALIGN_E0
  force_alpha_one: bool = False
  ema_decay: float = 0.0
  grad_accum: int = 1


def epoch_and_alpha(step_cfg: StepConfig, step: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The fractional epoch of micro-step `step` and LatentAlign's alpha(e) there."""
  epoch = jnp.asarray(step, jnp.float32) / step_cfg.steps_per_epoch
  alpha = latent_align_alpha(
    epoch,
    total_epochs=step_cfg.total_epochs,
    beta=step_cfg.latent_align_beta,
    e0_fraction=step_cfg.latent_align_e0,
    force_alpha_one=step_cfg.force_alpha_one,
  )
  return epoch, alpha


def model_inputs(batch: dict) -> Batch:
  """The `Batch` fields of a pipeline batch (extras such as `token` or `valid` are dropped)."""
  fields = {f.name for f in dataclasses.fields(Batch)}
  return Batch(**{k: v for k, v in batch.items() if k in fields})


def make_train_step(
  graphdef: nnx.GraphDef,
  *,
  optimizer: optax.GradientTransformation,
  lr_schedule: optax.Schedule,
  schedule: DDPMSchedule,
  loss_cfg: LossConfig,
  step_cfg: StepConfig,
):
  """Builds `train_step(state, batch) -> (state, metrics)` (jit it where it is called).

  The step's randomness is `fold_in(state.rng, state.step)`, so a resumed run draws the same
  numbers as an uninterrupted one.
  """

  def train_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    key = jax.random.fold_in(state.rng, state.step)
    epoch, alpha = epoch_and_alpha(step_cfg, state.step)
    model_batch = model_inputs(batch)

    def loss_fn(params):
      return drivefuture_loss(
        nnx.merge(graphdef, params), model_batch, key, alpha=alpha, schedule=schedule, cfg=loss_cfg
      )

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema_params
    if step_cfg.ema_decay > 0:
      # Once per optimizer update: optax.MultiSteps applies one on every grad_accum-th
      # micro-step (its counter runs with state.step); in between the parameters stand still.
      d = step_cfg.ema_decay
      updated = (state.step + 1) % step_cfg.grad_accum == 0
      ema = jax.tree.map(lambda e, p: jnp.where(updated, d * e + (1 - d) * p, e), ema, params)
    metrics = dict(
      metrics,
      grad_norm=optax.tree_utils.tree_norm(grads),
      lr=lr_schedule(state.step // step_cfg.grad_accum),
      epoch=epoch,
    )
    new_state = state.replace(
      step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema
    )
    return new_state, metrics

  return train_step


def make_eval_step(
  graphdef: nnx.GraphDef,
  *,
  schedule: DDPMSchedule,
  loss_cfg: LossConfig,
  step_cfg: StepConfig,
):
  """Builds `eval_step(params, batch, key, step) -> metrics`: the loss parts without a gradient.

  Validation draws its conditioning sources, timesteps and noise from `key` (fixed per
  validation batch, so successive validations compare like with like) and uses the LatentAlign
  alpha of training step `step`.
  """

  def eval_step(params, batch: dict, key: jax.Array, step: jax.Array) -> dict:
    _, alpha = epoch_and_alpha(step_cfg, step)
    _, metrics = drivefuture_loss(
      nnx.merge(graphdef, params),
      model_inputs(batch),
      key,
      alpha=alpha,
      schedule=schedule,
      cfg=loss_cfg,
    )
    return metrics

  return eval_step
