"""The LQR bicycle tracker of the PDM simulation against independent formulas."""

import numpy as np

from drivefuture_jax.metrics.pdm import simulation, toy_scene


def test_lqr_bicycle_tracks_straight_constant_speed():
  state = np.zeros(11)
  state[3] = 8.0
  poses = toy_scene.constant_velocity_poses(8.0)[None]
  sim = simulation.simulate_local_trajectories(poses, state)
  t = np.arange(41) * 0.1
  np.testing.assert_allclose(sim[0, :, 0], 8.0 * t, atol=0.05)
  np.testing.assert_allclose(sim[0, :, 1], 0.0, atol=1e-6)
  np.testing.assert_allclose(sim[0, :, 3], 8.0, atol=0.05)


def test_lateral_lqr_closed_form_matches_horizon_loop():
  rng = np.random.default_rng(1)
  b, h, dt, wb = 5, 10, 0.1, 3.089
  x0 = rng.normal(size=(b, 3)) * 0.3
  # The tracker linearises around velocities ramped by the longitudinal command.
  v0 = rng.uniform(0, 15, size=b)
  u = rng.normal(size=b) * 0.3
  v = v0[:, None] + u[:, None] * np.arange(h)[None]
  k = rng.normal(size=(b, h)) * 0.05
  a_mat = np.tile(np.eye(3), (b, 1, 1))
  b_mat = np.zeros((b, 3, 1))
  g = np.zeros((b, 3))
  inm = np.zeros((3, 1))
  inm[2] = dt
  for j in range(h):
    s = np.tile(np.eye(3), (b, 1, 1))
    s[:, 0, 1] = v[:, j] * dt
    s[:, 1, 2] = v[:, j] * dt / wb
    aff = np.zeros((b, 3))
    aff[:, 1] = -v[:, j] * k[:, j] * dt
    a_mat = s @ a_mat
    b_mat = s @ b_mat + inm
    g = np.einsum("bij,bj->bi", s, g) + aff
  err = np.einsum("bij,bj->bi", a_mat, x0) + g
  err[:, 1:] = np.arctan2(np.sin(err[:, 1:]), np.cos(err[:, 1:]))
  q = np.diag([1.0, 10.0, 0.0])
  bt_q = np.einsum("bji,jk->bik", b_mat, q)
  inv = -1.0 / (np.einsum("bij,bji->bi", bt_q, b_mat) + 1.0)
  expect = (inv * np.einsum("bij,bj->bi", bt_q, err))[:, 0]
  lin, curv = simulation._lateral_operators(h, dt, wb)
  monomials = np.stack([v0, u, v0 * v0, u * v0, u * u], -1)
  got = simulation._lateral_lqr(
    x0[:, 0],
    x0[:, 1],
    x0[:, 2],
    monomials,
    k @ curv,
    lin,
    horizon_time=h * dt,
    q_lateral=(1.0, 10.0, 0.0),
    r_lateral=1.0,
  )
  np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-12)
