"""Progressive Foresight Guidance weights (paper eqs. pfg_schedule, app_wkin, app_wtraj).

w_kin(r) = w_kin_max cos(pi r / (2 rho)) for r < rho, else 0 (decay form);
w_tw(r) = w_tw_max / 2 [1 - cos(pi (r - nu) / (1 - nu))] for r > nu, else 0 (rise form);
r = i / (S - 1) is the denoising progress, i the loop index, 0 at the noisiest step (design
choice 2). The two curves overlap on (nu, rho), handing over from the kinematic to the Tweedie
source.

A schedule is any `GuidanceSchedule` (`PFGSchedule` is the paper's). The sampler does not call
it: `step_weights` tabulates it at the sampler's S steps, outside jit, into `StepWeights`, an
array pytree that enters the jitted sampler as an argument, so a new schedule with the same S
reuses the compiled sampler.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import jax
import jax.numpy as jnp
from flax import struct

from drivefuture_jax import paper

Array = jax.Array


class GuidanceSchedule(Protocol):
  """Guidance weights as functions of the denoising progress r in [0, 1] (any shape)."""

  def w_kin(self, r: Array) -> Array:
    """Weight of the kinematic source, like r."""
    ...

  def w_tw(self, r: Array) -> Array:
    """Weight of the Tweedie source, like r."""
    ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class PFGSchedule:
  """Guidance weight schedule of PFG; the paper's defaults (1.5, 0.7) and (2.5, 0.3)."""

  w_kin_max: float = paper.W_KIN_MAX
  rho: float = paper.RHO
  w_tw_max: float = paper.W_TW_MAX
  nu: float = paper.NU

  def __post_init__(self):
    if not 0.0 < self.rho <= 1.0:
      raise ValueError(f"rho must be in (0, 1], got {self.rho}")
    if not 0.0 <= self.nu < 1.0:
      raise ValueError(f"nu must be in [0, 1), got {self.nu}")
    if self.w_kin_max < 0 or self.w_tw_max < 0:
      raise ValueError(f"guidance maxima must be >= 0, got {self.w_kin_max}, {self.w_tw_max}")

  def w_kin(self, r: Array) -> Array:
    r = jnp.asarray(r, jnp.float32)
    return jnp.where(r < self.rho, self.w_kin_max * jnp.cos(jnp.pi * r / (2 * self.rho)), 0.0)

  def w_tw(self, r: Array) -> Array:
    r = jnp.asarray(r, jnp.float32)
    rise = 0.5 * self.w_tw_max * (1.0 - jnp.cos(jnp.pi * (r - self.nu) / (1.0 - self.nu)))
    return jnp.where(r > self.nu, rise, 0.0)


def progress(num_steps: int) -> Array:
  """r_i = i / (S - 1) for i = 0 .. S - 1 (r = 0 for a single step)."""
  return jnp.arange(num_steps, dtype=jnp.float32) / max(num_steps - 1, 1)


@struct.dataclass
class StepWeights:
  """A guidance schedule tabulated at the sampler's steps i = 0 .. S - 1 (r_i = i / (S - 1)).

  Attributes:
    w_kin: (S,) float32, weight of the kinematic source at each step.
    w_tw: (S,) float32, weight of the Tweedie source at each step.

  The null branch's weight is not stored: eq. pfg_combine fixes it at 1 - w_kin - w_tw.
  """

  w_kin: Array
  w_tw: Array

  @property
  def num_steps(self) -> int:
    return self.w_kin.shape[0]

  def validate(self, num_steps: int | None = None) -> StepWeights:
    """Checks the shapes (and S when given); returns self. Works on traced arrays."""
    if jnp.ndim(self.w_kin) != 1 or jnp.shape(self.w_kin) != jnp.shape(self.w_tw):
      raise ValueError(
        f"StepWeights w_kin and w_tw must both be (S,), got {jnp.shape(self.w_kin)} and "
        f"{jnp.shape(self.w_tw)}; build them with step_weights(schedule, num_steps)"
      )
    if num_steps is not None and self.num_steps != num_steps:
      raise ValueError(
        f"StepWeights hold {self.num_steps} steps but the sampler takes {num_steps}; "
        f"tabulate the schedule with step_weights(schedule, {num_steps})"
      )
    return self


def step_weights(schedule: GuidanceSchedule, num_steps: int) -> StepWeights:
  """Tabulates a schedule at the sampler's S steps, eagerly (also when called under a trace).

  Args:
    schedule: the weight schedule, e.g. `PFGSchedule()`.
    num_steps: S, the sampler's reverse steps.

  Returns:
    `StepWeights` with concrete (S,) float32 arrays.
  """
  if num_steps < 1:
    raise ValueError(f"num_steps must be >= 1, got {num_steps}")
  with jax.ensure_compile_time_eval():
    r = progress(num_steps)
    w_kin = jnp.asarray(schedule.w_kin(r), jnp.float32)
    w_tw = jnp.asarray(schedule.w_tw(r), jnp.float32)
  return StepWeights(w_kin=w_kin, w_tw=w_tw).validate(num_steps)
