"""Evaluation's pieces that need no trained model: baselines, per-token noise, output identity."""

import jax
import numpy as np
import pytest

from drivefuture_jax.runs.evaluation import (
  BASELINES,
  baseline_trajectories,
  check_output_identity,
  token_keys,
)


def test_token_keys_do_not_depend_on_batching():
  tokens = ["a" * 16, "b" * 16, "c" * 16]
  together = jax.random.key_data(token_keys(tokens, seed=3))
  apart = np.concatenate([jax.random.key_data(token_keys([t], seed=3)) for t in tokens])
  np.testing.assert_array_equal(np.asarray(together), np.asarray(apart))
  other_seed = jax.random.key_data(token_keys(tokens, seed=4))
  assert not np.array_equal(np.asarray(together), np.asarray(other_seed))


def test_baselines():
  motion = np.array([[4.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
  human = np.arange(2 * 8 * 3, dtype=float).reshape(2, 8, 3)
  batch = {"ego_motion": motion, "trajectory": human, "has_trajectory": np.array([True, False])}
  cv = baseline_trajectories("constant_velocity", batch)
  np.testing.assert_allclose(cv[0, :, 0], 4.0 * 0.5 * np.arange(1, 9))
  np.testing.assert_array_equal(cv[1], 0.0)
  kin = baseline_trajectories("kinematic", batch)
  t = 0.5 * np.arange(1, 9)
  np.testing.assert_allclose(kin[0, :, 0], 4.0 * t + 0.5 * t**2, rtol=1e-6)
  got = baseline_trajectories("human", batch)
  np.testing.assert_array_equal(got[0], human[0])
  np.testing.assert_array_equal(got[1], cv[1])  # no logged future: constant velocity
  with pytest.raises(ValueError, match="constant_velocity"):
    baseline_trajectories("oracle", batch)
  assert set(BASELINES) == {"constant_velocity", "kinematic", "human"}


def test_output_identity_refuses_another_planner(tmp_path):
  identity = {"planner": "run step 3", "split": "navtest", "sampler": {"num_steps": 10}, "seed": 0}
  check_output_identity(tmp_path, identity)
  check_output_identity(tmp_path, dict(identity))  # the same evaluation resumes
  with pytest.raises(ValueError, match="differs in sampler"):
    check_output_identity(tmp_path, {**identity, "sampler": {"num_steps": 20}})
