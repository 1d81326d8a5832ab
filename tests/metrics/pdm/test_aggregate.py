"""Two-stage aggregation: Gaussian weights and group scores worked out by hand."""

import numpy as np
import pytest

from drivefuture_jax.data.splits import TwoStageGroup, TwoStageMapping
from drivefuture_jax.metrics.pdm import aggregate


def test_gaussian_weights_by_hand():
  w = aggregate.gaussian_weights(
    np.array([0.0, 0.0]), np.array([[0.0, 0.0], [0.3, 0.4], [1.0, 0.0]])
  )
  raw = np.exp(-np.array([0.0, 0.25, 1.0]) / 0.2)
  np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-12)
  # Far from every start: the kernel underflows and the weights become uniform.
  far = aggregate.gaussian_weights(np.array([1e3, 0.0]), np.zeros((4, 2)))
  np.testing.assert_allclose(far, 0.25)


def test_two_stage_aggregation_by_hand():
  mapping = TwoStageMapping((TwoStageGroup("o", "p", (("n1", "q1"), ("n2", "q2"))),))
  rows = {
    "o": {"score": 0.8, "endpoint_x": 0.0, "endpoint_y": 0.0},
    "p": {"score": 0.6, "endpoint_x": 10.0, "endpoint_y": 0.0},
    "n1": {"score": 1.0, "start_point_x": 0.0, "start_point_y": 0.0},
    "n2": {"score": 0.0, "start_point_x": 0.3, "start_point_y": 0.0},
    "q1": {"score": 0.5, "start_point_x": 10.0, "start_point_y": 0.4},
    "q2": {"score": 1.0, "start_point_x": 10.0, "start_point_y": 0.0},
  }
  agg = aggregate.two_stage_scores(rows, mapping, ["score"])
  w_now = np.array([1.0, np.exp(-0.09 / 0.2)])
  w_now /= w_now.sum()
  w_prev = np.array([np.exp(-0.16 / 0.2), 1.0])
  w_prev /= w_prev.sum()
  g_now = 0.8 * (w_now @ [1.0, 0.0])
  g_prev = 0.6 * (w_prev @ [0.5, 1.0])
  assert agg["combined"]["score"] == pytest.approx((g_now + g_prev) / 2, rel=1e-12)
  assert agg["stage_one"]["score"] == pytest.approx(0.7)
  assert agg["groups"] == 1 and not agg["skipped_groups"]
  assert agg["group_values"] == {"o": agg["combined"]}
  del rows["q2"]
  assert aggregate.two_stage_scores(rows, mapping, ["score"])["groups"] == 0


def test_column_means_skip_missing_and_non_finite_values():
  rows = [{"a": 1.0, "b": None}, {"a": float("nan"), "b": None}, {"a": 4.0}, {"a": "0.5"}]
  assert aggregate.column_means(rows, ["a", "b"]) == {"a": 5.5 / 3, "b": None}
  assert [aggregate.finite_or_none(v) for v in (None, np.nan, np.inf, 2, "0.25")] == [
    None,
    None,
    None,
    2.0,
    0.25,
  ]
