"""Future-conditioned DiT epsilon_theta (paper Sec. 3.3): zero-initialised future attention,
output shapes for one and T action tokens, rows sharing scene and future keys/values, batched
equals per-example, no recompiles."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.dit import DiTPlanner
from tests.numpy_params import numpy_params

B, T, C, D, N, K = 3, 8, 4, 16, 5, 3


def _planner(**kwargs):
  kw = dict(num_layers=2, num_heads=2, ffn_dim=32, horizon=T, action_dim=C)
  return DiTPlanner(D, **{**kw, **kwargs}, rngs=nnx.Rngs(jax.random.key(0, impl="unsafe_rbg")))


def _initialised(**kwargs):
  """The planner with its own initialisers, compiled as one program (eager init is slow)."""
  graphdef, _ = nnx.split(nnx.eval_shape(lambda: _planner(**kwargs)))
  params = jax.jit(lambda: nnx.split(_planner(**kwargs))[1])()
  return graphdef, params


def _filled(**kwargs):
  """The planner with parameters drawn in numpy (`tests.numpy_params`)."""
  return numpy_params(lambda: _planner(**kwargs), seed=1, scale_noise=0.0, other=0.02)


def _with_future_attention(params, scale=0.3):
  """A copy whose future cross-attention output projections are nonzero, as after training."""
  rng = np.random.default_rng(0)

  def perturb(path, x):
    if _is_future_out_kernel(path):
      return jnp.asarray(scale * rng.standard_normal(x.shape), jnp.float32)
    return x

  return jax.tree_util.tree_map_with_path(perturb, params)


def _is_future_out_kernel(path):
  names = [k.key for k in path if isinstance(k, jax.tree_util.DictKey)]
  return names[-3:] == ["future_attn", "out", "kernel"]


def _future_out_kernels(params):
  leaves = jax.tree_util.tree_flatten_with_path(params)[0]
  return [np.asarray(x) for path, x in leaves if _is_future_out_kernel(path)]


@functools.partial(jax.jit, static_argnums=0)
def _forward(graphdef, params, a_s, t, z_t, z_future):
  return nnx.merge(graphdef, params)(a_s, t, z_t, z_future)


def _inputs(seed=0, b=B):
  rng = np.random.default_rng(seed)
  f = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)
  return f(b, T, C), jnp.asarray(rng.integers(0, 100, b)), f(b, N, D), f(b, K, D)


@pytest.fixture(scope="module")
def planner():
  graphdef, params = _initialised()
  return graphdef, params, _with_future_attention(params)


def test_state_is_params_only():
  model = nnx.eval_shape(_planner)
  assert not jax.tree.leaves(nnx.state(model, nnx.Not(nnx.Param)))


def test_zero_init_future_attention_ignores_future_latent(planner):
  """A fresh block ignores Z^c_{t+T} (zero-init output projection); a trained one does not."""
  graphdef, fresh, trained = planner
  kernels = _future_out_kernels(fresh)
  assert len(kernels) == 2 and all((k == 0).all() for k in kernels)
  assert all(np.abs(k).min() > 0 for k in _future_out_kernels(trained))
  a_s, t, z_t, z_f = _inputs()
  out = _forward(graphdef, fresh, a_s, t, z_t, z_f)
  assert out.shape == (B, T, C) and out.dtype == jnp.float32
  assert np.abs(np.asarray(out)).sum() > 0
  np.testing.assert_array_equal(out, _forward(graphdef, fresh, a_s, t, z_t, 100.0 * z_f))
  np.testing.assert_array_equal(out, _forward(graphdef, fresh, a_s, t, z_t, None))

  got = _forward(graphdef, trained, a_s, t, z_t, z_f)
  assert np.abs(np.asarray(got - _forward(graphdef, trained, a_s, t, z_t, -z_f))).max() > 1e-3
  assert np.abs(np.asarray(got - _forward(graphdef, trained, a_s, t, z_t, None))).max() > 1e-3
  # the rest of the network is unchanged by the perturbation: without Z^c it is the fresh output
  chex.assert_trees_all_close(_forward(graphdef, trained, a_s, t, z_t, None), out, atol=1e-6)


def test_output_depends_on_timestep_and_scene(planner):
  graphdef, _, trained = planner
  a_s, t, z_t, z_f = _inputs()
  out = _forward(graphdef, trained, a_s, t, z_t, z_f)
  assert np.abs(np.asarray(out - _forward(graphdef, trained, a_s, t + 7, z_t, z_f))).max() > 1e-4
  assert np.abs(np.asarray(out - _forward(graphdef, trained, a_s, t, -z_t, z_f))).max() > 1e-4


def test_batched_equals_per_example(planner):
  graphdef, _, trained = planner
  a_s, t, z_t, z_f = _inputs(1)
  batched = _forward(graphdef, trained, a_s, t, z_t, z_f)
  for i in range(B):
    one = _forward(graphdef, trained, a_s[i : i + 1], t[i : i + 1], z_t[i : i + 1], z_f[i : i + 1])
    chex.assert_trees_all_close(batched[i : i + 1], one, rtol=1e-5, atol=1e-5)


def _rows_forward(model, a_rows, t, z_t, z_groups):
  """predict_noise on R rows per scene with Gf = 1, 2 and R future latents, and with e_s shared
  by all scenes, in one program."""
  e_s = model.time_embedding(t)
  skv = model.scene_kv(z_t)
  outs = [model.predict_noise(a_rows, e_s, skv, model.future_kv(z)) for z in z_groups]
  shared = model.predict_noise(a_rows, model.time_embedding(t[0]), skv, None)
  return outs, shared


def test_rows_share_scene_and_future_keys_values(planner):
  """Row r of R uses future latent r // (R / Gf): predict_noise over rows equals the training
  form called row by row with that latent."""
  graphdef, _, trained = planner
  r = 4
  rng = np.random.default_rng(2)
  a_rows = jnp.asarray(rng.standard_normal((B, r, T, C)), jnp.float32)
  _, t, z_t, _ = _inputs(2)
  z_groups = [jnp.asarray(rng.standard_normal((B, gf, K, D)), jnp.float32) for gf in (1, 2, r)]
  run = jax.jit(lambda p, *a: _rows_forward(nnx.merge(graphdef, p), *a))
  outs, shared = run(trained, a_rows, t, z_t, z_groups)
  for out, z in zip(outs, z_groups, strict=True):
    gf = z.shape[1]
    assert out.shape == (B, r, T, C)
    for row in range(r):
      ref = _forward(graphdef, trained, a_rows[:, row], t, z_t, z[:, row // (r // gf)])
      chex.assert_trees_all_close(out[:, row], ref, rtol=1e-5, atol=1e-5)
  # e_s of shape (D,) is shared by all scenes: the same as every scene at timestep t[0]
  t0 = jnp.full_like(t, t[0])
  for row in (0, r - 1):
    ref = _forward(graphdef, trained, a_rows[:, row], t0, z_t, None)
    chex.assert_trees_all_close(shared[:, row], ref, rtol=1e-5, atol=1e-5)


def test_rows_not_divisible_by_future_latents_is_an_error():
  graphdef, params = nnx.split(nnx.eval_shape(_planner))

  def run(params, a_rows, z):
    model = nnx.merge(graphdef, params)
    skv = model.scene_kv(jnp.zeros((B, N, D)))
    return model.predict_noise(a_rows, jnp.zeros((D,)), skv, model.future_kv(z))

  with pytest.raises(ValueError, match="3 rows per scene cannot share 2 future latents"):
    jax.eval_shape(run, params, jnp.zeros((B, 3, T, C)), jnp.zeros((B, 2, K, D)))


def test_single_and_per_step_action_tokens():
  """One token of T * C values, or T tokens of C values (paper's ablation), same output shape."""
  single = nnx.eval_shape(lambda: _planner(action_tokens="single"))
  per_step = nnx.eval_shape(lambda: _planner(action_tokens="per_step"))
  assert single.action_in.kernel.shape == (T * C, D) and single.token_pos.shape == (1, D)
  assert per_step.action_in.kernel.shape == (C, D) and per_step.token_pos.shape == (T, D)
  assert per_step.action_out.kernel.shape == (D, C)
  with pytest.raises(ValueError, match="action_tokens"):
    _planner(action_tokens="per_channel")

  graphdef, params = _filled(action_tokens="per_step")
  a_s, t, z_t, z_f = _inputs(3)
  out = _forward(graphdef, params, a_s, t, z_t, z_f)
  assert out.shape == (B, T, C) and out.dtype == jnp.float32
  # the T tokens attend to each other: noise at the first step changes the last step's output
  moved = _forward(graphdef, params, a_s.at[:, 0].add(1.0), t, z_t, z_f)
  assert np.abs(np.asarray(moved - out)[:, -1]).max() > 1e-5


def test_without_future_conditioning_has_no_future_attention():
  model = nnx.eval_shape(lambda: _planner(use_future=False))
  assert not any(hasattr(blk, "future_attn") for blk in model.blocks)
  assert model.future_kv(jnp.zeros((B, 1, K, D))) == []
  graphdef, params = nnx.split(model)
  forward = lambda p, *a: nnx.merge(graphdef, p)(*a)
  assert jax.eval_shape(forward, params, *_inputs()).shape == (B, T, C)


def test_no_recompilation_across_denoising_steps(planner):
  graphdef, _, trained = planner
  _, _, z_t, z_f = _inputs(4)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def step(params, a_s, s, z_t, z_f):
    model = nnx.merge(graphdef, params)
    e_s = model.time_embedding(s)
    return model.predict_noise(a_s, e_s, model.scene_kv(z_t), model.future_kv(z_f[:, None]))

  rng = np.random.default_rng(4)
  outs = []
  for s in (99, 50, 0):
    a_s = jnp.asarray(rng.standard_normal((B, 2, T, C)), jnp.float32)
    outs.append(step(trained, a_s, jnp.full((B,), s), z_t, z_f))
  assert not np.allclose(np.asarray(outs[0]), np.asarray(outs[1]))
