"""Scorer model shapes and jit; loss values on hand-computed cases; vocabulary dropout."""

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.layers import dot_product_attention
from drivefuture_jax.scorer import IMITATION, METRICS, loss, model, select

TINY = model.ScorerModelConfig(
  backbone="tiny",
  backbone_width=8,
  anchor_grid=(1, 4),
  d_model=32,
  num_heads=4,
  ffn_dim=64,
  num_layers=2,
  attention_block=16,
  dtype="float32",
)


@pytest.fixture(scope="module")
def tiny_scorer():
  return model.build_scorer(TINY, seed=0)


def _inputs(b=2, seed=0):
  rng = np.random.default_rng(seed)
  images = jnp.asarray(rng.integers(0, 256, (b, 2, 2, 32, 128, 3)), jnp.uint8)
  status = jnp.asarray(rng.normal(size=(b, 8)), jnp.float32)
  return images, status


def test_shapes_jit_and_shared_vocabulary(tiny_scorer):
  images, status = _inputs()
  vocab = jnp.asarray(np.random.default_rng(1).normal(size=(37, 40, 3)), jnp.float32)
  graphdef, params = nnx.split(tiny_scorer)
  assert not jax.tree.leaves(nnx.state(tiny_scorer, nnx.Not(nnx.Param)))

  @jax.jit
  @chex.assert_max_traces(n=1)
  def run(params, images, status, cand):
    return nnx.merge(graphdef, params)(images, status, cand)

  out = run(params, images, status, vocab)
  assert set(out) == {*METRICS, IMITATION}
  for v in out.values():
    assert v.shape == (2, 37) and v.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(v)))
  # A shared vocabulary is the same as the vocabulary repeated per scene.
  forward = jax.jit(lambda p, i, s, c: nnx.merge(graphdef, p)(i, s, c))
  per_scene = forward(params, images, status, jnp.broadcast_to(vocab, (2, 37, 40, 3)))
  chex.assert_trees_all_close(out, per_scene, atol=1e-5)
  # Scenes differ, so their scores do.
  assert not np.allclose(out[IMITATION][0], out[IMITATION][1])
  # Second call with new values does not retrace.
  run(params, *_inputs(seed=2), vocab)
  with pytest.raises(ValueError, match="interpolate_to_10hz"):
    tiny_scorer(images, status, jnp.zeros((5, 8, 3)))


def test_blockwise_attention_equals_plain_attention():
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=(2, 37, 4, 8)), jnp.float32) for _ in range(3))
  want = dot_product_attention(q, k, v)
  np.testing.assert_allclose(model.blockwise_attention(q, k, v, block=8), want, atol=1e-5)
  g = jax.grad(lambda q: model.blockwise_attention(q, k, v, block=8).sum())(q)
  np.testing.assert_allclose(
    g, jax.grad(lambda q: dot_product_attention(q, k, v).sum())(q), atol=1e-5
  )


def test_score_proposals_picks_a_proposal_and_keeps_every_score(tiny_scorer):
  images, status = _inputs()
  proposals = jnp.asarray(np.random.default_rng(3).normal(size=(2, 5, 8, 3)), jnp.float32)
  vocab = select.interpolate_to_10hz(jnp.asarray(np.random.default_rng(4).normal(size=(7, 8, 3))))
  graphdef, params = nnx.split(tiny_scorer)

  @functools.partial(jax.jit, static_argnames="candidates")
  def run(params, images, status, proposals, candidates="proposals"):
    return select.score_proposals(
      nnx.merge(graphdef, params), images, status, proposals, vocab, candidates=candidates
    )

  out = run(params, images, status, proposals)
  assert out.scores.shape == (2, 12) and out.proposal_scores.shape == (2, 5)
  assert np.all(np.asarray(out.proposal_index) >= 0)
  np.testing.assert_array_equal(out.proposal_index, np.argmax(out.proposal_scores, 1))
  np.testing.assert_allclose(
    out.trajectory, np.asarray(proposals)[np.arange(2), np.asarray(out.proposal_index)]
  )
  both = run(params, images, status, proposals, candidates="proposals+vocab")
  np.testing.assert_array_equal(both.index, np.argmax(both.scores, 1))
  np.testing.assert_allclose(both.scores, out.scores, atol=1e-5)
  # The scorer alone: no proposals, the chosen vocabulary entry at 2 Hz.
  alone = run(params, images, status, proposals[:, :0], candidates="vocab")
  assert alone.scores.shape == (2, 7) and np.all(np.asarray(alone.proposal_index) == -1)
  np.testing.assert_array_equal(alone.index, np.argmax(alone.scores, 1))
  np.testing.assert_allclose(
    alone.trajectory, np.asarray(vocab)[np.asarray(alone.index)][:, select.POSES_2HZ], atol=1e-6
  )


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
