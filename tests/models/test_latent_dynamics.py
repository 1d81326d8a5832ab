"""Latent dynamics predictor f_psi (paper Sec. 3.1, App. B.3): hoisted scene keys/values equal
attention over [Z_t || E_tau] from scratch, shapes, dependence on the trajectory tokens, batched
equals per-example, no recompiles across intents."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.latent_dynamics import LatentDynamicsPredictor
from tests.numpy_params import numpy_params

B, N, T, K, D = 2, 5, 4, 3, 16


def _predictor():
  return LatentDynamicsPredictor(
    D, num_queries=K, num_layers=2, num_heads=2, ffn_dim=32, rngs=nnx.Rngs(0)
  )


def _build(seed=0):
  """The predictor with parameters drawn in numpy (`tests.numpy_params`; queries N(0, 1))."""
  return numpy_params(_predictor, seed=seed, named={"queries": 1.0})


def from_scratch(model, z_t, e_tau):
  """Z_hat = f_psi(Q_f; C), C = [Z_t || E_tau] projected whole in every layer (no hoisting).

  z_t: (B, N, D); e_tau: (B, T, D) -> (B, K, D).
  """
  context = jnp.concatenate([z_t, e_tau], axis=1)
  q = jnp.broadcast_to(model.queries[...], (z_t.shape[0], *model.queries.shape))
  for layer in model.layers:
    q = layer(q, *layer.cross_attn.kv(context))
  return q


@functools.partial(jax.jit, static_argnums=0)
def _call(graphdef, params, z_t, e_tau):
  return nnx.merge(graphdef, params)(z_t, e_tau)


def _normal(seed, *shape):
  return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), jnp.float32)


@pytest.fixture(scope="module")
def model():
  return _build()


def test_state_is_params_only():
  assert not jax.tree.leaves(nnx.state(nnx.eval_shape(_predictor), nnx.Not(nnx.Param)))


def test_hoisted_scene_kv_equals_prediction_from_scratch(model):
  """predict(scene_kv(Z_t), E_tau) over R intents, the scene projected once, equals f_psi over
  the concatenated context for each intent separately."""
  graphdef, params = model
  r = 3
  z_t, e_rows = _normal(0, B, N, D), _normal(1, B, r, T, D)

  @jax.jit
  def both(params, z_t, e_rows):
    m = nnx.merge(graphdef, params)
    hoisted = m.predict(m.scene_kv(z_t), e_rows)
    scratch = jnp.stack([from_scratch(m, z_t, e_rows[:, i]) for i in range(r)], axis=1)
    return hoisted, scratch

  hoisted, scratch = both(params, z_t, e_rows)
  assert hoisted.shape == (B, r, K, D) and hoisted.dtype == jnp.float32
  chex.assert_trees_all_close(hoisted, scratch, rtol=1e-5, atol=1e-5)
  chex.assert_trees_all_close(_call(graphdef, params, z_t, e_rows[:, 1]), scratch[:, 1], atol=1e-5)


def test_scene_kv_shapes():
  graphdef, params = nnx.split(nnx.eval_shape(_predictor))
  kv = jax.eval_shape(lambda p, z: nnx.merge(graphdef, p).scene_kv(z), params, _normal(0, B, N, D))
  assert len(kv) == 2
  assert all(k.shape == v.shape == (B, N, 2, D // 2) for k, v in kv)


def test_output_depends_on_trajectory_tokens_and_scene(model):
  graphdef, params = model
  z_t, e_tau = _normal(2, B, N, D), _normal(3, B, T, D)
  out = _call(graphdef, params, z_t, e_tau)
  assert out.shape == (B, K, D)
  assert np.abs(np.asarray(out - _call(graphdef, params, z_t, -e_tau))).max() > 1e-3
  assert np.abs(np.asarray(out - _call(graphdef, params, -z_t, e_tau))).max() > 1e-3
  # each of the K learned queries reads out its own future token
  assert np.abs(np.asarray(out[:, 0] - out[:, 1])).max() > 1e-3


def test_context_is_a_set_of_tokens(model):
  """f_psi has no positions of its own (E_tau carries the tokenizer's): reordering the scene
  tokens or the trajectory tokens leaves Z_hat unchanged."""
  graphdef, params = model
  z_t, e_tau = _normal(4, B, N, D), _normal(5, B, T, D)
  out = _call(graphdef, params, z_t, e_tau)
  perm_n, perm_t = np.random.default_rng(0).permutation(N), np.arange(T)[::-1]
  chex.assert_trees_all_close(
    _call(graphdef, params, z_t[:, perm_n], e_tau[:, perm_t]), out, rtol=1e-5, atol=1e-5
  )


def test_batched_equals_per_example(model):
  graphdef, params = model
  z_t, e_tau = _normal(6, B, N, D), _normal(7, B, T, D)
  batched = _call(graphdef, params, z_t, e_tau)
  for i in range(B):
    one = _call(graphdef, params, z_t[i : i + 1], e_tau[i : i + 1])
    chex.assert_trees_all_close(batched[i : i + 1], one, rtol=1e-5, atol=1e-5)


def test_no_recompilation_across_intents(model):
  """The Tweedie branch calls predict with new trajectory tokens at every step."""
  graphdef, params = model
  z_t = _normal(8, B, N, D)
  scene_kv = jax.jit(lambda p, z: nnx.merge(graphdef, p).scene_kv(z))(params, z_t)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def predict(params, scene_kv, e_rows):
    return nnx.merge(graphdef, params).predict(scene_kv, e_rows)

  outs = [predict(params, scene_kv, _normal(9 + s, B, 2, T, D)) for s in range(3)]
  assert outs[0].shape == (B, 2, K, D)
  assert np.abs(np.asarray(outs[0] - outs[1])).max() > 1e-3
