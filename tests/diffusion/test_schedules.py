"""DDPM schedule, forward process, Tweedie and reverse steps against plain numpy formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax.diffusion.schedules import DDPMSchedule


def test_squaredcos_betas_match_formula():
  n = 100
  f = lambda t: math.cos((t / n + 0.008) / 1.008 * math.pi / 2) ** 2
  ref = np.array([min(1 - f(i + 1) / f(i), 0.999) for i in range(n)])
  s = DDPMSchedule()
  np.testing.assert_allclose(s.betas, ref, rtol=1e-12)
  ab = s.alphas_cumprod
  assert ab[0] > 0.999 and ab[-1] < 1e-3 and np.all(np.diff(ab) < 0)


def test_tweedie_identity_recovers_a0():
  s = DDPMSchedule()
  key = jax.random.key(0)
  a0 = jax.random.normal(key, (5, 8, 4))
  eps = jax.random.normal(jax.random.key(1), a0.shape)
  t = jnp.array([0, 10, 50, 90, 99])
  a_s = s.q_sample(a0, t, eps)
  np.testing.assert_allclose(s.tweedie_x0(a_s, eps, t), a0, rtol=1e-3, atol=1e-3)
  ab = s.alphas_cumprod[np.asarray(t)][:, None, None]
  np.testing.assert_allclose(a_s, np.sqrt(ab) * a0 + np.sqrt(1 - ab) * eps, rtol=1e-5, atol=1e-5)


def test_ddpm_step_matches_posterior_formula():
  s = DDPMSchedule(clip_sample=False)
  rng = np.random.default_rng(0)
  x, eps, z = (rng.normal(size=(3, 8, 4)) for _ in range(3))
  t = 40
  ab = s.alphas_cumprod
  beta = s.betas[t]
  x0 = (x - np.sqrt(1 - ab[t]) * eps) / np.sqrt(ab[t])
  mean = (
    np.sqrt(ab[t - 1]) * beta / (1 - ab[t]) * x0
    + np.sqrt(1 - beta) * (1 - ab[t - 1]) / (1 - ab[t]) * x
  )
  var = (1 - ab[t - 1]) / (1 - ab[t]) * beta
  ref = mean + np.sqrt(var) * z
  out = s.ddpm_step(jnp.asarray(x), jnp.asarray(eps), t, t - 1, jnp.asarray(z))
  np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)


def test_last_step_returns_clipped_x0_without_noise():
  s = DDPMSchedule()
  x = jnp.full((2, 8, 4), 5.0)
  eps = jnp.zeros_like(x)
  out = np.asarray(s.ddpm_step(x, eps, 0, -1, jnp.ones_like(x)))
  # (dx, dy) clip at clip_range standard deviations, (sin, cos) at 1
  np.testing.assert_allclose(out[..., :2], 4.0, atol=1e-6)
  np.testing.assert_allclose(out[..., 2:], 1.0, atol=1e-6)
  out_ddim = np.asarray(s.ddim_step(x, eps, 0, -1, jnp.ones_like(x)))
  np.testing.assert_allclose(out_ddim, out, atol=1e-6)
  small = jnp.full((2, 8, 4), 0.5)
  np.testing.assert_allclose(
    s.ddpm_step(small, eps, 0, -1, eps), 0.5 / np.sqrt(s.alphas_cumprod[0]), rtol=1e-5
  )


def test_inference_timesteps():
  s = DDPMSchedule()
  full = s.inference_timesteps(100)
  assert full[0] == 99 and full[-2] == 0 and full[-1] == -1 and len(full) == 101
  np.testing.assert_array_equal(
    s.inference_timesteps(10), [90, 80, 70, 60, 50, 40, 30, 20, 10, 0, -1]
  )
  with pytest.raises(ValueError):
    s.inference_timesteps(0)


@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_reverse_steps_sample_the_data_distribution_under_the_exact_noise(method):
  """With the exact eps of Gaussian data, E[eps | a_s] = sqrt(1 - ab)(a_s - sqrt(ab) mu) /
  (ab s^2 + 1 - ab), both the ancestral DDPM and the deterministic DDIM reverse processes end at
  N(mu, s^2): a gap between them with a learned eps is the model's error (an ODE carries it
  along; ancestral noise contracts it), not the steppers'. (Data narrower than the last step's
  noise, about 0.025 here, come out narrower: the last step returns E[a_0 | a_s], not a draw.)"""
  sched = DDPMSchedule(clip_sample=False)
  mu = jnp.asarray([1.5, -0.5, 0.0, 0.8])
  sd = jnp.asarray([0.3, 1.0, 0.6, 0.4])
  n = 20_000
  timesteps = sched.inference_timesteps(100)
  key = jax.random.key(7)
  a = jax.random.normal(key, (n, 4))
  for i, (t, t_prev) in enumerate(zip(timesteps[:-1], timesteps[1:], strict=True)):
    ab = sched.alpha_bar(t)
    eps = jnp.sqrt(1 - ab) * (a - jnp.sqrt(ab) * mu) / (ab * sd**2 + 1 - ab)
    noise = jax.random.normal(jax.random.fold_in(key, i), a.shape)
    step = sched.ddpm_step if method == "ddpm" else sched.ddim_step
    a = step(a, eps, jnp.asarray(t), jnp.asarray(t_prev), noise)
  np.testing.assert_allclose(a.mean(0), mu, atol=0.02)
  np.testing.assert_allclose(a.std(0), sd, rtol=0.05, atol=2e-3)
