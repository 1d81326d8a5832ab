"""TrainState: one pytree of arrays that starts at step 0, with EMA only when asked for."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from drivefuture_jax.training.state import TrainState


def test_create_with_and_without_ema():
  params = {"w": jnp.arange(3.0)}
  with_ema = TrainState.create(params, optax.adam(1e-3), seed=4, ema=True)
  assert int(with_ema.step) == 0 and with_ema.step.dtype == jnp.int32
  np.testing.assert_array_equal(np.asarray(with_ema.ema_params["w"]), np.arange(3.0))
  assert with_ema.ema_params["w"] is not params["w"]  # a copy, not an alias
  without = TrainState.create(params, optax.adam(1e-3), seed=4, ema=False)
  assert without.ema_params == {}
  np.testing.assert_array_equal(np.asarray(without.rng), np.asarray(jax.random.PRNGKey(4)))
  # every leaf is an array: the whole state is what a checkpoint saves
  assert all(hasattr(x, "shape") for x in jax.tree.leaves(with_ema))
