"""Selection: the GTRS score against a plain-numpy version, argmax over proposals or all."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax.scorer import IMITATION, METRICS, select


def _np_sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def _np_score(lg):
  imi = lg[IMITATION]
  log_softmax = imi - imi.max(-1, keepdims=True)
  log_softmax = log_softmax - np.log(np.exp(log_softmax).sum(-1, keepdims=True))
  s = _np_sigmoid
  return (
    0.01 * log_softmax
    + 0.1 * np.log(s(lg["traffic_light_compliance"]))
    + 0.5 * np.log(s(lg["no_at_fault_collisions"]))
    + 0.5 * np.log(s(lg["drivable_area_compliance"]))
    + 0.5 * np.log(s(lg["driving_direction_compliance"]))
    + 3.0
    * np.log(
      5 * s(lg["time_to_collision_within_bound"])
      + 5 * s(lg["ego_progress"])
      + 2 * s(lg["lane_keeping"])
    )
  )


def _logits(shape, seed=0):
  rng = np.random.default_rng(seed)
  return {k: rng.normal(0, 2, shape).astype(np.float32) for k in (*METRICS, IMITATION)}


def test_selection_score_equals_the_numpy_formula():
  lg = _logits((3, 11))
  ours = np.asarray(jax.jit(select.selection_score)(lg))
  np.testing.assert_allclose(
    ours, _np_score({k: v.astype(np.float64) for k, v in lg.items()}), rtol=1e-5, atol=1e-5
  )


def test_hand_made_logits_pick_the_safe_candidate():
  # Candidate 1 is confidently safe and progressing; 0 collides; 2 leaves the road.
  big = 8.0
  lg = {k: np.full((1, 3), big, np.float32) for k in (*METRICS, IMITATION)}
  lg["no_at_fault_collisions"][0, 0] = -big
  lg["drivable_area_compliance"][0, 2] = -big
  lg[IMITATION][0] = [5.0, 0.0, 5.0]  # imitation prefers the bad ones, weakly
  scores = select.selection_score(lg)
  assert int(select.select(scores, num_vocab=0, candidates="proposals")[0]) == 1
  # Weighted sum: EP alone moves the choice among otherwise equal candidates.
  lg2 = {k: np.zeros((1, 2), np.float32) for k in (*METRICS, IMITATION)}
  lg2["ego_progress"][0] = [-3.0, 3.0]
  assert (
    int(select.select(select.selection_score(lg2), num_vocab=0, candidates="proposals")[0]) == 1
  )


def test_proposals_only_never_picks_a_vocabulary_entry():
  rng = np.random.default_rng(0)
  scores = rng.normal(size=(64, 10 + 4)).astype(np.float32)
  scores[:, :10] += 100.0  # the vocabulary always scores higher
  idx = np.asarray(select.select(jnp.asarray(scores), num_vocab=10, candidates="proposals"))
  assert np.all(idx >= 10)
  np.testing.assert_array_equal(idx, scores[:, 10:].argmax(1) + 10)
  both = np.asarray(select.select(jnp.asarray(scores), num_vocab=10, candidates="proposals+vocab"))
  np.testing.assert_array_equal(both, scores.argmax(1))
  assert np.all(both < 10)
  with pytest.raises(ValueError, match="proposals\\+vocab"):
    select.select(jnp.asarray(scores), num_vocab=10, candidates="all")
  with pytest.raises(ValueError, match="leaves no proposal"):
    select.select(jnp.asarray(scores), num_vocab=14, candidates="proposals")


def test_vocabulary_alone_picks_among_the_vocabulary():
  rng = np.random.default_rng(1)
  scores = rng.normal(size=(32, 10 + 4)).astype(np.float32)
  scores[:, 10:] += 100.0  # the proposals always score higher, and are not candidates
  idx = np.asarray(select.select(jnp.asarray(scores), num_vocab=10, candidates="vocab"))
  np.testing.assert_array_equal(idx, scores[:, :10].argmax(1))
  alone = np.asarray(select.select(jnp.asarray(scores[:, :10]), num_vocab=10, candidates="vocab"))
  np.testing.assert_array_equal(alone, idx)
  with pytest.raises(ValueError, match="needs vocabulary entries"):
    select.select(jnp.asarray(scores), num_vocab=0, candidates="vocab")


def test_select_is_jitted_once_per_layout():
  @jax.jit
  @chex.assert_max_traces(n=1)
  def run(lg):
    return select.select(select.selection_score(lg), num_vocab=3, candidates="proposals")

  for seed in range(3):
    assert int(run(_logits((2, 8), seed))[0]) >= 3


def test_interpolation_in_jax_equals_numpy():
  poses = np.random.default_rng(0).normal(size=(2, 5, 8, 3))
  np.testing.assert_allclose(
    np.asarray(jax.jit(select.interpolate_to_10hz)(jnp.asarray(poses, jnp.float32))),
    select.interpolate_to_10hz(poses),
    atol=1e-5,
  )
  np.testing.assert_allclose(select.to_2hz(select.interpolate_to_10hz(poses)), poses, atol=1e-12)


def test_selection_weights_check_themselves():
  with pytest.raises(ValueError, match="collision"):
    select.SelectionWeights(collision=-1.0)
