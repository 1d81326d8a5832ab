"""DDPM noise schedules, the forward process, Tweedie's x0 and DDPM/DDIM reverse steps.

Design choice 1: 100 training timesteps, squared-cosine betas (`squaredcos_cap_v2`, the schedule
of the public diffusion-policy planner this setup matches), epsilon prediction, x0 clipped inside
the reverse step. Our actions are (dx, dy) normalised by mean and standard deviation (design
choice 4) plus (sin, cos): clipping keeps (sin, cos) in [-1, 1] and (dx, dy) within
+-clip_range standard deviations (4 by default: [-1, 1] would cap the speed at mean + 1 std, about
15 m/s with navtrain's statistics).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from drivefuture_jax import paper

Array = jax.Array


def squaredcos_betas(num_timesteps: int, max_beta: float = 0.999) -> np.ndarray:
  """betas from alpha_bar(t) = cos^2((t + 0.008) / 1.008 * pi / 2) (Nichol & Dhariwal)."""
  alpha_bar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  return np.array(
    [
      min(1 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), max_beta)
      for i in range(num_timesteps)
    ],
    np.float64,
  )


@dataclasses.dataclass(frozen=True, kw_only=True)
class DDPMSchedule:
  """A discrete DDPM noise schedule with epsilon prediction.

  Attributes:
    num_train_timesteps: number of training timesteps (timesteps 0 .. n - 1).
    beta_schedule: 'squaredcos_cap_v2' or 'linear'.
    beta_start, beta_end: range of the linear schedule.
    clip_sample: clip x0 inside the reverse step.
    clip_range: the clip bound.
  """

  num_train_timesteps: int = paper.NUM_TRAIN_TIMESTEPS
  beta_schedule: str = paper.BETA_SCHEDULE
  beta_start: float = 1e-4
  beta_end: float = 0.02
  clip_sample: bool = True
  clip_range: float = 4.0

  def __post_init__(self):
    if self.num_train_timesteps < 2:
      raise ValueError(f"num_train_timesteps must be >= 2, got {self.num_train_timesteps}")
    if self.beta_schedule not in ("squaredcos_cap_v2", "linear"):
      raise ValueError(f"unknown beta_schedule {self.beta_schedule!r}: squaredcos_cap_v2 | linear")
    if self.clip_range <= 0:
      raise ValueError(f"clip_range must be positive, got {self.clip_range}")

  @property
  def betas(self) -> np.ndarray:
    if self.beta_schedule == "linear":
      return np.linspace(self.beta_start, self.beta_end, self.num_train_timesteps)
    return squaredcos_betas(self.num_train_timesteps)

  @property
  def alphas_cumprod(self) -> np.ndarray:
    """alpha_bar_s for s = 0 .. n - 1, float64 on the host."""
    return np.cumprod(1.0 - self.betas)

  def alpha_bar(self, t: Array) -> Array:
    """alpha_bar at integer timesteps t (any shape); alpha_bar(-1) = 1 (the clean sample)."""
    table = jnp.asarray(np.concatenate([[1.0], self.alphas_cumprod]), jnp.float32)
    return table[jnp.asarray(t, jnp.int32) + 1]

  def q_sample(self, a0: Array, t: Array, noise: Array) -> Array:
    """Forward process a_s = sqrt(ab_s) a_0 + sqrt(1 - ab_s) eps (paper eq. ddpm_fwd).

    Args:
      a0: clean actions (B, ...).
      t: timesteps (B,).
      noise: eps, like a0.
    """
    ab = _expand(self.alpha_bar(t), a0)
    return jnp.sqrt(ab) * a0 + jnp.sqrt(1.0 - ab) * noise

  def tweedie_x0(self, a_s: Array, eps: Array, t: Array) -> Array:
    """Tweedie's estimate a0_hat = (a_s - sqrt(1 - ab_s) eps) / sqrt(ab_s) (paper eq. tweedie)."""
    ab = _expand(self.alpha_bar(t), a_s)
    return (a_s - jnp.sqrt(1.0 - ab) * eps) / jnp.sqrt(ab)

  def _clip(self, x0: Array) -> Array:
    """Clips x0 to the data range: (dx, dy) to +-clip_range, (sin, cos) to [-1, 1]."""
    if not self.clip_sample:
      return x0
    if x0.shape[-1] == 4:
      bound = jnp.asarray([self.clip_range, self.clip_range, 1.0, 1.0], x0.dtype)
      return jnp.clip(x0, -bound, bound)
    return jnp.clip(x0, -self.clip_range, self.clip_range)

  def ddpm_step(self, a_s: Array, eps: Array, t: Array, t_prev: Array, noise: Array) -> Array:
    """Ancestral step from timestep t to t_prev < t (t_prev = -1 gives the clean sample).

    With t_prev = t - 1 this is the DDPM posterior q(a_{t-1} | a_t, a0_hat) with the
    'fixed_small' variance; larger jumps use the effective beta 1 - ab_t / ab_prev.
    """
    ab_t = self.alpha_bar(t)
    ab_prev = self.alpha_bar(t_prev)
    beta = 1.0 - ab_t / ab_prev
    x0 = self._clip(self.tweedie_x0(a_s, eps, t))
    c0 = jnp.sqrt(ab_prev) * beta / (1.0 - ab_t)
    ct = jnp.sqrt(1.0 - beta) * (1.0 - ab_prev) / (1.0 - ab_t)
    var = jnp.maximum((1.0 - ab_prev) / (1.0 - ab_t) * beta, 1e-20)
    std = jnp.where(t_prev >= 0, jnp.sqrt(var), 0.0)
    return c0 * x0 + ct * a_s + std * noise

  def ddim_step(
    self, a_s: Array, eps: Array, t: Array, t_prev: Array, noise: Array, eta: float = 0.0
  ) -> Array:
    """DDIM step from t to t_prev (eta = 0: deterministic)."""
    ab_t = self.alpha_bar(t)
    ab_prev = self.alpha_bar(t_prev)
    x0 = self._clip(self.tweedie_x0(a_s, eps, t))
    eps = (a_s - jnp.sqrt(ab_t) * x0) / jnp.sqrt(1.0 - ab_t)
    sigma = eta * jnp.sqrt((1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev))
    direction = jnp.sqrt(jnp.maximum(1.0 - ab_prev - sigma**2, 0.0)) * eps
    return jnp.sqrt(ab_prev) * x0 + direction + sigma * noise

  def inference_timesteps(self, num_steps: int) -> np.ndarray:
    """Descending timesteps for `num_steps` reverse steps ('leading' spacing), and -1 at the end.

    Returns:
      (num_steps + 1,) int32: t_0 > t_1 > ... > t_{S-1} >= 0 and t_S = -1.
    """
    n = self.num_train_timesteps
    if not 1 <= num_steps <= n:
      raise ValueError(f"num_steps must be in [1, {n}], got {num_steps}")
    ratio = n // num_steps
    steps = (np.arange(num_steps) * ratio)[::-1]
    return np.concatenate([steps, [-1]]).astype(np.int32)


def _expand(x: Array, like: Array) -> Array:
  """Broadcasts per-sample values (B,) against (B, ...) arrays; scalars pass through."""
  x = jnp.asarray(x)
  return x.reshape(x.shape + (1,) * (like.ndim - x.ndim)) if x.ndim else x
