"""OptimizerSettings: the paper's defaults, refused values, and the learning-rate schedules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax import paper
from drivefuture_jax.training.optimizer import OptimizerSettings, make_optimizer


def test_defaults_are_the_papers_adam():
  s = OptimizerSettings()
  assert (s.learning_rate, s.name, s.grad_clip) == (paper.LEARNING_RATE, "adam", paper.GRAD_CLIP)


@pytest.mark.parametrize(
  "kwargs, match",
  [
    ({"name": "lion"}, "train.optimizer"),
    ({"grad_accum": 0}, "train.grad_accum"),
    ({"learning_rate": 0.0}, "train.learning_rate"),
  ],
)
def test_bad_settings_name_the_config_field(kwargs, match):
  with pytest.raises(ValueError, match=match):
    OptimizerSettings(**kwargs)


def test_warmup_then_cosine_reaches_zero_at_the_end():
  _, schedule = make_optimizer(
    OptimizerSettings(learning_rate=1.0, warmup_steps=10, cosine_decay=True), total_updates=110
  )
  assert float(schedule(0)) == 0.0 and float(schedule(10)) == pytest.approx(1.0)
  assert float(schedule(60)) == pytest.approx(0.5, abs=1e-6) and float(schedule(110)) < 1e-6
  # runs shorter than a warm-up, or of one update, still get a schedule
  for warmup, total in ((0, 1), (10, 5), (1, 1)):
    _, short = make_optimizer(
      OptimizerSettings(learning_rate=1.0, warmup_steps=warmup, cosine_decay=True),
      total_updates=total,
    )
    assert all(0.0 <= float(short(i)) <= 1.0 for i in range(total + 2))
  _, constant = make_optimizer(OptimizerSettings(learning_rate=0.3))
  assert float(constant(0)) == float(constant(10_000)) == pytest.approx(0.3)


def test_accumulation_applies_one_update_every_k_micro_steps():
  tx, _ = make_optimizer(OptimizerSettings(learning_rate=0.1, name="sgd", grad_accum=2))
  params = {"w": jnp.ones(3)}
  state = tx.init(params)
  grads = {"w": jnp.full(3, 2.0)}
  updates, state = tx.update(grads, state, params)
  np.testing.assert_array_equal(np.asarray(updates["w"]), 0.0)  # the first micro-step waits
  updates, state = tx.update({"w": jnp.zeros(3)}, state, params)
  # the mean of the two micro-gradients (1.0 each), clipped to global norm 1, times -lr
  expected = -0.1 * np.full(3, 1.0) / np.linalg.norm(np.full(3, 1.0))
  np.testing.assert_allclose(np.asarray(jax.device_get(updates["w"])), expected, rtol=1e-6)
