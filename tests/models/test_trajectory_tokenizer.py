"""Trajectory representation, tokenizer and kinematic rollout against plain numpy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.trajectory_tokenizer import (
  TrajectoryTokenizer,
  action_to_trajectory,
  kinematic_rollout,
  trajectory_to_action,
)

MEAN, STD = (2.9502, 0.0607), (4.5253, 5.0728)


def test_kinematic_rollout_matches_equation():
  """Accelerating (a . v > 0): the paper's formula, unclamped."""
  v, a = np.array([4.0, 0.5]), np.array([1.0, -0.2])
  out = np.asarray(kinematic_rollout(jnp.asarray(v), jnp.asarray(a), horizon=8, dt=0.5))
  for k in range(1, 9):
    t = 0.5 * k
    np.testing.assert_allclose(out[k - 1, 0], v[0] * t + 0.5 * a[0] * t * t, rtol=1e-6)
    np.testing.assert_allclose(out[k - 1, 1], v[1] * t + 0.5 * a[1] * t * t, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
      out[k - 1, 2], np.arctan2(v[1] + a[1] * t, v[0] + a[0] * t), rtol=1e-5
    )


def _paper_formula(v, a, t):
  """The paper's unclamped eq. kin_extrap at time t, as (x, y, theta)."""
  return (
    v[0] * t + 0.5 * a[0] * t * t,
    v[1] * t + 0.5 * a[1] * t * t,
    math.atan2(v[1] + a[1] * t, v[0] + a[0] * t),
  )


def _reference_rollout(v, a, horizon=8, dt=0.5):
  """The clamped rollout of one scene, scalar by scalar: the paper's formula until the speed
  along the direction of travel reaches zero, then the pose where it did."""
  speed = math.hypot(v[0], v[1])
  ux, uy = (v[0] / speed, v[1] / speed) if speed > 0.01 else (1.0, 0.0)
  a_par = a[0] * ux + a[1] * uy
  t_stop = speed / -a_par if a_par < 0 else math.inf
  poses = []
  for k in range(1, horizon + 1):
    t = k * dt
    if t < t_stop:
      poses.append(_paper_formula(v, a, t))
      continue
    x, y, _ = _paper_formula(v, a, t_stop)
    heading = math.atan2(y, x) if math.hypot(x, y) > 0.01 else math.atan2(uy, ux)
    poses.append((x, y, heading))
  return np.array(poses)


def test_braking_ego_stops_and_holds_its_pose():
  # 6 m/s, -3 m/s^2: stops after 2 s, 6 m ahead; the paper's formula is back at x = 0 at 4 s
  out = np.asarray(kinematic_rollout(jnp.asarray([6.0, 0.0]), jnp.asarray([-3.0, 0.0])))
  t = 0.5 * np.arange(1, 9)
  np.testing.assert_allclose(out[:4, 0], 6 * t[:4] - 1.5 * t[:4] ** 2, rtol=1e-6)
  np.testing.assert_allclose(out[3:, 0], 6.0, rtol=1e-6)
  np.testing.assert_allclose(out[:, 1:], 0.0, atol=1e-7)
  assert _paper_formula((6.0, 0.0), (-3.0, 0.0), 4.0)[0] == 0.0  # what the clamp removes
  # a lateral component: the stop holds the direction of the distance covered
  out = np.asarray(kinematic_rollout(jnp.asarray([5.0, 0.0]), jnp.asarray([-2.0, 0.4])))
  x, y, _ = _paper_formula((5.0, 0.0), (-2.0, 0.4), 2.5)
  np.testing.assert_allclose(out[4:], np.tile([x, y, math.atan2(y, x)], (4, 1)), rtol=1e-5)
  assert np.all(np.diff(out[:, 0]) >= 0)
  # standing, braking against the heading: it stays where it is, heading 0
  still = np.asarray(kinematic_rollout(jnp.zeros(2), jnp.asarray([-1.0, 0.0])))
  np.testing.assert_array_equal(still, 0.0)
  # reversing (v_x < 0) and braking (a_x > 0): it stops too, behind the rear axle
  back = np.asarray(kinematic_rollout(jnp.asarray([-2.0, 0.0]), jnp.asarray([1.0, 0.0])))
  np.testing.assert_allclose(back[3:, 0], -2.0, rtol=1e-6)


def test_kinematic_rollout_matches_a_scalar_reference_in_a_jitted_batch():
  rng = np.random.default_rng(0)
  v = np.concatenate([rng.uniform(-1, 12, (40, 1)), rng.normal(0, 0.5, (40, 1))], -1)
  a = rng.normal(0, 2.0, (40, 2))
  v[:4] = 0.0  # standing: starting off, braking, sideways
  a[:4] = [[1.5, 0.0], [-1.0, 0.2], [0.0, 0.5], [0.0, 0.0]]
  v[4], a[4] = [5.0, 0.0], [-2.0, 0.0]  # stops at 2.5 s, between two steps
  v[5], a[5] = [4.0, 0.0], [-2.0, 0.0]  # stops at 2.0 s, on a step
  fn = jax.jit(lambda v, a: kinematic_rollout(v, a, horizon=8, dt=0.5))
  out = np.asarray(fn(jnp.asarray(v.reshape(8, 5, 2)), jnp.asarray(a.reshape(8, 5, 2))))
  assert out.shape == (8, 5, 8, 3)
  ref = np.stack([_reference_rollout(v[i], a[i]) for i in range(40)])
  np.testing.assert_allclose(out.reshape(40, 8, 3), ref, rtol=1e-5, atol=2e-5)
  braking = np.array([np.isfinite(_stop_time(v[i], a[i])) for i in range(40)])
  assert 10 < braking.sum() < 35  # both cases are exercised


def _stop_time(v, a):
  speed = math.hypot(*v)
  u = np.asarray(v) / speed if speed > 0.01 else np.array([1.0, 0.0])
  a_par = float(np.dot(a, u))
  return speed / -a_par if a_par < 0 else math.inf


def test_action_round_trip_and_normalisation():
  rng = np.random.default_rng(0)
  traj = np.cumsum(rng.normal([3, 0, 0.02], [1, 0.3, 0.05], (4, 8, 3)), axis=1)
  traj[..., 2] = np.arctan2(np.sin(traj[..., 2]), np.cos(traj[..., 2]))
  a = np.asarray(trajectory_to_action(jnp.asarray(traj), MEAN, STD))
  deltas = np.diff(np.concatenate([np.zeros((4, 1, 2)), traj[..., :2]], axis=1), axis=1)
  np.testing.assert_allclose(a[..., :2], (deltas - MEAN) / STD, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(a[..., 2], np.sin(traj[..., 2]), atol=1e-6)
  np.testing.assert_allclose(a[..., 3], np.cos(traj[..., 2]), atol=1e-6)
  back = np.asarray(action_to_trajectory(jnp.asarray(a), MEAN, STD))
  np.testing.assert_allclose(back, traj, atol=1e-4)


def test_tokenizer_is_layernorm_of_projection_plus_position():
  tok = TrajectoryTokenizer(16, horizon=8, traj_mean=MEAN, traj_std=STD, rngs=nnx.Rngs(0))
  traj = jnp.asarray(np.cumsum(np.ones((2, 8, 3)) * [2.0, 0.1, 0.0], axis=1))
  a = np.asarray(trajectory_to_action(traj, MEAN, STD))
  h = (
    a @ np.asarray(tok.proj.kernel[...]) + np.asarray(tok.proj.bias[...]) + np.asarray(tok.pos[...])
  )
  mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
  ref = (h - mu) / np.sqrt(var + 1e-5) * np.asarray(tok.norm.scale[...]) + np.asarray(
    tok.norm.bias[...]
  )
  np.testing.assert_allclose(np.asarray(tok(traj)), ref, rtol=1e-4, atol=1e-4)
  assert tok.null((3,)).shape == (3, 8, 16)


def test_tokenizer_rejects_bad_statistics():
  with pytest.raises(ValueError, match="positive"):
    TrajectoryTokenizer(16, horizon=8, traj_mean=MEAN, traj_std=(1.0, 0.0), rngs=nnx.Rngs(0))
