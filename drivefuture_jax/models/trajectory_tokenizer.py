"""Trajectory representation, tokenizer phi_tau and the kinematic rollout tau^kin.

A trajectory tau is T poses (x_k, y_k, theta_k) in the current rear-axle frame at dt spacing. The
planning action is its normalised differential form a = (dx_bar, dy_bar, sin theta, cos theta)
(paper eq. app_tokenizer): dx_k = x_k - x_{k-1} with x_0 = y_0 = 0, dx_bar = (dx - mu_x) / sigma_x.
The diffusion model denoises `a`; the tokenizer embeds it for the latent dynamics predictor.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.layers import Linear, layer_norm

Array = jax.Array


def trajectory_to_action(trajectory: Array, mean: Sequence[float], std: Sequence[float]) -> Array:
  """(x, y, theta) poses -> normalised differential action.

  Args:
    trajectory: (..., T, 3) poses in the current rear-axle frame.
    mean: per-step (dx, dy) mean mu.
    std: per-step (dx, dy) scale sigma.

  Returns:
    (..., T, 4) actions (dx_bar, dy_bar, sin theta, cos theta).
  """
  xy = trajectory[..., :2]
  prev = jnp.concatenate([jnp.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], axis=-2)
  delta = (xy - prev - jnp.asarray(mean, xy.dtype)) / jnp.asarray(std, xy.dtype)
  theta = trajectory[..., 2:3]
  return jnp.concatenate([delta, jnp.sin(theta), jnp.cos(theta)], axis=-1)


def action_to_trajectory(action: Array, mean: Sequence[float], std: Sequence[float]) -> Array:
  """Normalised differential action -> (x, y, theta) poses by cumulative sum (paper eq. tweedie).

  Args:
    action: (..., T, 4).
    mean, std: the normalisation statistics used by `trajectory_to_action`.

  Returns:
    (..., T, 3) poses; theta = atan2(sin, cos).
  """
  delta = action[..., :2] * jnp.asarray(std, action.dtype) + jnp.asarray(mean, action.dtype)
  xy = jnp.cumsum(delta, axis=-2)
  theta = jnp.arctan2(action[..., 2], action[..., 3])[..., None]
  return jnp.concatenate([xy, theta], axis=-1)


STANDSTILL_SPEED = 0.01
"""m/s: below this speed the ego counts as standing, and its heading (+x) is the direction of
travel the kinematic rollout brakes against."""

STANDSTILL_DISTANCE = 0.01
"""m: a stop closer than this to the start holds the heading of the direction of travel."""


def kinematic_rollout(
  velocity: Array, acceleration: Array, *, horizon: int = 8, dt: float = 0.5
) -> Array:
  """Constant-acceleration extrapolation tau^kin (paper eq. kin_extrap), clamped at standstill.

  x_k = v_x t_k + a_x t_k^2 / 2, y_k = v_y t_k + a_y t_k^2 / 2,
  theta_k = atan2(v_y + a_y t_k, v_x + a_x t_k), t_k = k dt, k = 1..T.

  The clamp (ours; the paper writes the formula above without it): where the acceleration
  opposes the motion, a_par = a . v / |v| < 0 (v = 0: against the ego's heading, a_x < 0), the
  formula would brake through zero speed and drive backwards, so the ego stops at
  t* = |v| / |a_par| instead: poses at t_k >= t* are the pose at t*, their heading the direction
  of the distance covered, atan2(y(t*), x(t*)) (the formula's own heading at t* is that of the
  lateral velocity a_perp t* left over, sideways). Before t*, and wherever the ego accelerates
  (a_par >= 0), the rollout is the paper's formula unchanged.

  Args:
    velocity: (..., 2) ego velocity (v_x, v_y) in the ego frame, m/s.
    acceleration: (..., 2) ego acceleration (a_x, a_y), m/s^2.
    horizon: T.
    dt: step in seconds.

  Returns:
    (..., T, 3) poses.
  """
  velocity, acceleration = jnp.asarray(velocity), jnp.asarray(acceleration)
  dtype = jnp.promote_types(jnp.promote_types(velocity.dtype, acceleration.dtype), jnp.float32)
  velocity, acceleration = velocity.astype(dtype), acceleration.astype(dtype)
  t = dt * jnp.arange(1, horizon + 1, dtype=dtype)  # (T,)
  speed = jnp.linalg.norm(velocity, axis=-1)  # (...)
  moving = speed > STANDSTILL_SPEED
  forward = jnp.where(
    moving[..., None],
    velocity / jnp.where(moving, speed, 1.0)[..., None],
    jnp.asarray([1.0, 0.0], dtype),
  )
  a_par = jnp.sum(acceleration * forward, axis=-1)
  braking = a_par < 0
  t_stop = jnp.where(braking, speed / jnp.where(braking, -a_par, 1.0), jnp.inf)  # (...)
  t_stop = t_stop[..., None]  # (..., 1)

  def position(time):  # time (..., T) or (..., 1) -> (..., T or 1, 2)
    return velocity[..., None, :] * time[..., None] + 0.5 * acceleration[..., None, :] * (
      time[..., None] ** 2
    )

  xy = position(jnp.minimum(t, t_stop))
  vel_k = velocity[..., None, :] + acceleration[..., None, :] * t[:, None]
  heading = jnp.arctan2(vel_k[..., 1], vel_k[..., 0])
  stop_xy = position(jnp.where(braking[..., None], t_stop, 0.0))[..., 0, :]  # (..., 2)
  far = jnp.linalg.norm(stop_xy, axis=-1) > STANDSTILL_DISTANCE
  held = jnp.where(
    far,
    jnp.arctan2(stop_xy[..., 1], stop_xy[..., 0]),
    jnp.arctan2(forward[..., 1], forward[..., 0]),
  )
  theta = jnp.where(t < t_stop, heading, held[..., None])
  return jnp.concatenate([xy, theta[..., None]], axis=-1)


class TrajectoryTokenizer(nnx.Module):
  """phi_tau: trajectory -> T tokens, LN(W_tau a_k + p_k); plus the learned null sequence E_null."""

  def __init__(
    self,
    d_model: int,
    *,
    horizon: int,
    traj_mean: Sequence[float],
    traj_std: Sequence[float],
    rngs: nnx.Rngs,
    dtype=jnp.float32,
  ):
    if len(traj_mean) != 2 or len(traj_std) != 2 or min(traj_std) <= 0:
      raise ValueError(
        f"trajectory statistics must be 2 means and 2 positive scales, got "
        f"mean={traj_mean}, std={traj_std}"
      )
    self.traj_mean = tuple(float(x) for x in traj_mean)
    self.traj_std = tuple(float(x) for x in traj_std)
    self.horizon = horizon
    self.proj = Linear(4, d_model, rngs=rngs, dtype=dtype)
    self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (horizon, d_model)))
    self.norm = layer_norm(d_model, rngs)
    self.null_tokens = nnx.Param(0.02 * jax.random.normal(rngs.params(), (horizon, d_model)))

  def __call__(self, trajectory: Array) -> Array:
    """trajectory: (..., T, 3) -> E_tau (..., T, D)."""
    action = trajectory_to_action(trajectory, self.traj_mean, self.traj_std)
    return self.norm(self.proj(action) + self.pos[...])

  def null(self, batch_shape: tuple[int, ...]) -> Array:
    """E_null broadcast to (*batch_shape, T, D)."""
    e = self.null_tokens[...]
    return jnp.broadcast_to(e, (*batch_shape, *e.shape))
