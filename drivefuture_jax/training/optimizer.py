"""Optimizer: Adam with global-norm clipping, optional warmup/cosine, gradient accumulation."""

from __future__ import annotations

import dataclasses

import optax

from drivefuture_jax import paper


def learning_rate_schedule(
  learning_rate: float, *, warmup_steps: int = 0, cosine_decay: bool = False, total_steps: int = 1
) -> optax.Schedule:
  """Constant (the paper), or linear warmup then cosine decay to zero, over optimizer updates."""
  if cosine_decay:
    warmup = max(warmup_steps, 1)  # optax decays over total - warmup > 0 steps
    return optax.warmup_cosine_decay_schedule(
      0.0, learning_rate, warmup, max(total_steps, warmup + 1)
    )
  if warmup_steps > 0:
    return optax.join_schedules(
      [
        optax.linear_schedule(0.0, learning_rate, warmup_steps),
        optax.constant_schedule(learning_rate),
      ],
      [warmup_steps],
    )
  return optax.constant_schedule(learning_rate)


OPTIMIZERS = {
  "adam": optax.adam,
  "adamw": optax.adamw,
  "sgd": optax.sgd,
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimizerSettings:
  """The optimizer of a run (the paper's: Adam 1e-4, clip 1.0, 5 accumulated micro-steps).

  Attributes:
    learning_rate: peak learning rate.
    name: one of OPTIMIZERS.
    grad_clip: global-norm clip of the (accumulated) gradient; <= 0 disables it.
    grad_accum: micro-batches averaged per update, via `optax.MultiSteps`.
    warmup_steps: linear warmup, in optimizer updates.
    cosine_decay: cosine decay to zero over the run's updates after the warmup.
  """

  learning_rate: float = paper.LEARNING_RATE
  name: str = "adam"
  grad_clip: float = paper.GRAD_CLIP
  grad_accum: int = 1
  warmup_steps: int = 0
  cosine_decay: bool = False

  def __post_init__(self):
    if self.name not in OPTIMIZERS:
      raise ValueError(f"train.optimizer must be one of {sorted(OPTIMIZERS)}, got {self.name!r}")
    if self.grad_accum < 1:
      raise ValueError(f"train.grad_accum must be >= 1, got {self.grad_accum}")
    if not self.learning_rate > 0:
      raise ValueError(f"train.learning_rate must be > 0, got {self.learning_rate}")


def make_optimizer(
  settings: OptimizerSettings, *, total_updates: int = 1
) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """The optimizer of `settings`: clipping, then Adam(lr) (or another of OPTIMIZERS), wrapped in
  `optax.MultiSteps` when gradients are accumulated.

  Args:
    settings: the optimizer's settings.
    total_updates: optimizer updates of the whole run (the cosine schedule's length).

  Returns:
    (optimizer, schedule); `schedule(update_count)` is the learning rate.
  """
  schedule = learning_rate_schedule(
    settings.learning_rate,
    warmup_steps=settings.warmup_steps,
    cosine_decay=settings.cosine_decay,
    total_steps=total_updates,
  )
  parts = [optax.clip_by_global_norm(settings.grad_clip)] if settings.grad_clip > 0 else []
  tx = optax.chain(*parts, OPTIMIZERS[settings.name](schedule))
  if settings.grad_accum > 1:
    tx = optax.MultiSteps(tx, every_k_schedule=settings.grad_accum)
  return tx, schedule
