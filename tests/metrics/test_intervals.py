"""The seed-and-token bootstrap against a plain loop, and the paired difference's properties."""

import numpy as np
import pytest

from drivefuture_jax.metrics.intervals import (
  bootstrap_interval,
  paired_difference,
  seed_token_mean,
)


def test_point_estimate_is_the_mean_of_seed_means_over_finite_tokens():
  values = np.array([[1.0, np.nan, 3.0], [4.0, 4.0, 4.0]])
  assert seed_token_mean(values) == pytest.approx((2.0 + 4.0) / 2)


def test_interval_equals_a_plain_loop_with_the_same_draws():
  rng = np.random.default_rng(1)
  values = rng.random((3, 40))
  got = bootstrap_interval(values, num_samples=300, seed=7)
  draws = np.random.default_rng(7)
  s_idx, t_idx = draws.integers(0, 3, (300, 3)), draws.integers(0, 40, (300, 40))
  est = [np.mean([values[s, t_idx[b]].mean() for s in s_idx[b]]) for b in range(300)]
  low, high = np.percentile(est, [2.5, 97.5])
  assert got.low == pytest.approx(low) and got.high == pytest.approx(high)
  assert got.low < got.mean < got.high


def test_paired_difference_cancels_what_the_rows_share():
  rng = np.random.default_rng(2)
  difficulty = rng.random(200)  # per-token difficulty shared by both rows
  a = np.stack([difficulty + 0.05 + 0.01 * rng.standard_normal(200) for _ in range(3)])
  b = np.stack([difficulty + 0.01 * rng.standard_normal(200) for _ in range(3)])
  diff = paired_difference(a, b, num_samples=500)
  assert diff.mean == pytest.approx(0.05, abs=0.005) and diff.low > 0.04 and diff.high < 0.06
  # unpaired intervals are far wider: the token difficulty does not cancel
  width = bootstrap_interval(a, num_samples=500)
  assert (width.high - width.low) > 5 * (diff.high - diff.low)
  assert paired_difference(a, a).mean == 0.0


def test_shapes_are_checked():
  with pytest.raises(ValueError, match="seeds, tokens"):
    bootstrap_interval(np.zeros(5))
  with pytest.raises(ValueError, match="equal shapes"):
    paired_difference(np.zeros((2, 3)), np.zeros((2, 4)))
  with pytest.raises(ValueError, match="no finite"):
    bootstrap_interval(np.array([[np.nan, np.nan], [1.0, 2.0]]))
