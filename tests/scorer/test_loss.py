"""Scorer loss values on hand-computed cases; imitation targets; vocabulary dropout."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax.scorer import IMITATION, METRICS, loss


def test_loss_of_uninformed_logits_is_hand_computable():
  b, k = 3, 10
  logits = {n: jnp.zeros((b, k)) for n in (*METRICS, IMITATION)}
  rng = np.random.default_rng(0)
  targets = {n: jnp.asarray(rng.integers(0, 2, (b, k)), jnp.float32) for n in METRICS}
  imi = jax.nn.softmax(jnp.asarray(rng.normal(size=(b, k))), -1)
  total, terms = loss.scorer_loss(logits, targets, imi)
  # BCE(0, t) = log 2 for any t; CE of a uniform prediction = log K for any soft label.
  assert float(total) == pytest.approx(18 * math.log(2) + math.log(k), rel=1e-6)
  assert float(terms["time_to_collision_within_bound_loss"]) == pytest.approx(4 * math.log(2))
  assert float(terms["imitation_loss"]) == pytest.approx(math.log(k), rel=1e-6)


def test_loss_terms_on_hand_made_values():
  x = 2.0
  logits = {n: jnp.full((1, 2), x) for n in (*METRICS, IMITATION)}
  targets = {n: jnp.asarray([[1.0, 0.0]]) for n in METRICS}
  targets["no_at_fault_collisions"] = jnp.asarray([[1.0, 0.5]])  # 0.5 counts as 0
  targets["ego_progress"] = jnp.asarray([[0.25, 0.25]])
  imi = jnp.asarray([[1.0, 0.0]])
  _, terms = loss.scorer_loss(logits, targets, imi)
  sp = lambda z: math.log1p(math.exp(z))  # softplus
  binary = (sp(-x) + sp(x)) / 2
  assert float(terms["no_at_fault_collisions_loss"]) == pytest.approx(3 * binary, rel=1e-6)
  assert float(terms["lane_keeping_loss"]) == pytest.approx(2 * binary, rel=1e-6)
  ep = 0.25 * sp(-x) + 0.75 * sp(x)
  assert float(terms["ego_progress_loss"]) == pytest.approx(2 * ep, rel=1e-6)
  assert float(terms["imitation_loss"]) == pytest.approx(math.log(2), rel=1e-6)
  # A masked-out scene does not count.
  two = {n: jnp.concatenate([v, v + 5]) for n, v in logits.items()}
  t2 = {n: jnp.concatenate([v, v]) for n, v in targets.items()}
  _, masked = loss.scorer_loss(
    two, t2, jnp.concatenate([imi, imi]), mask=jnp.asarray([True, False])
  )
  chex.assert_trees_all_close(masked, terms, atol=1e-6)


def test_imitation_target_is_the_softmax_of_scaled_distances():
  gt = np.zeros((1, 8, 3))
  near = gt[0].copy()
  near[3, 0] = 0.5  # one pose 0.5 m off: d = 0.25, d / sigma = 0.5
  far = gt[0].copy()
  far[:, 2] = 1.0  # heading off by 1 rad at all 8 poses: d = 8
  vocab = np.stack([gt[0], near, far])
  got = np.asarray(loss.imitation_target(vocab, gt, sigma=0.5))
  want = np.exp([0.0, -0.5, -16.0])
  np.testing.assert_allclose(got[0], want / want.sum(), rtol=1e-5)


def test_vocabulary_dropout_keeps_half_at_random():
  a = np.asarray(loss.vocabulary_dropout(jax.random.key(0), 16384))
  b = np.asarray(loss.vocabulary_dropout(jax.random.key(1), 16384))
  assert a.shape == (8192,) and len(np.unique(a)) == 8192
  assert a.min() >= 0 and a.max() < 16384
  assert not np.array_equal(np.sort(a), np.sort(b))
  # Every entry is kept half of the time.
  keys = jax.random.split(jax.random.key(2), 400)
  drawn = np.asarray(jax.vmap(lambda key: loss.vocabulary_dropout(key, 10))(keys))
  kept = np.bincount(drawn.ravel(), minlength=10)
  assert np.all(np.abs(kept / 400 - 0.5) < 0.1)
  assert loss.vocabulary_dropout(jax.random.key(0), 10, keep=0.3).shape == (3,)
  with pytest.raises(ValueError, match="fraction"):
    loss.vocabulary_dropout(jax.random.key(0), 10, keep=0.0)
