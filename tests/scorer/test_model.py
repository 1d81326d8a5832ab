"""Scorer model shapes and jit, blockwise attention, and the model picking proposals."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models.layers import dot_product_attention
from drivefuture_jax.scorer import IMITATION, METRICS, model, select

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
