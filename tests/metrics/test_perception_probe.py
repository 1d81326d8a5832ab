"""The perception probe's pieces: ridge regression cross-validated by log, its R^2 and interval,
and the ground-truth agent state of hand-made frames."""

import math

import numpy as np
import pytest

from drivefuture_jax.metrics import perception_probe as probe


def _features(n=120, p=60, logs=6, seed=0):
  rng = np.random.default_rng(seed)
  x = rng.normal(size=(n, p))
  groups = np.repeat(np.arange(logs), n // logs)
  return rng, x, groups


def test_a_linear_target_is_recovered_and_noise_is_not():
  rng, x, groups = _features()
  w = rng.normal(size=x.shape[1])
  linear = x @ w + 3.0 + 0.05 * rng.normal(size=len(x))
  noise = rng.normal(size=len(x))
  out = probe.probe_targets(x, {"linear": linear, "noise": noise}, groups, num_samples=500)
  lin, noi = out["linear"], out["noise"]
  assert lin["r2"] > 0.98 and lin["low"] > 0.95 and lin["high"] <= 1.0
  # noise: about 0 (a little below: each log is predicted by the other logs' mean)
  assert -0.1 < noi["r2"] < 0.05 and -0.3 < noi["low"] and noi["high"] < 0.1
  assert (lin["tokens"], lin["logs"], lin["varying_logs"]) == (120, 6, 6)
  # the interval brackets the point estimate; a constant target and a sparse one are reported
  assert lin["low"] <= lin["r2"] <= lin["high"]
  sparse = np.full(len(x), np.nan)
  sparse[:5] = 1.0
  out = probe.probe_targets(x, {"flat": np.ones(len(x)), "sparse": sparse}, groups)
  assert out["flat"]["r2"] is None and "constant" in out["flat"]["note"]
  assert out["sparse"]["r2"] is None and out["sparse"]["tokens"] == 5
  assert out["flat"]["varying_logs"] == 0


def test_the_folds_are_the_logs():
  """Each log has its own feature signature and its own random target value: folds of tokens
  memorise it (R^2 ~ 1), folds of logs, as the probe uses, cannot predict an unseen log."""
  rng, x, groups = _features(n=60, p=200, logs=6, seed=1)
  x = x + 3.0 * rng.normal(size=(6, x.shape[1]))[groups]
  y = rng.normal(size=6)[groups]
  by_log = probe.r2_score(y, probe.out_of_fold_predictions(x, y, groups))
  by_token = probe.r2_score(y, probe.out_of_fold_predictions(x, y, np.arange(60) % 5))
  assert by_token > 0.9 and by_log < 0.0
  assert probe.probe_targets(x, {"y": y}, groups)["y"]["r2"] == pytest.approx(by_log)
  with pytest.raises(probe.ProbeError, match="at least 2 logs"):
    probe.out_of_fold_predictions(x, y, np.zeros(len(y)))


def test_ridge_predictions_match_the_primal_solution():
  rng, x, _ = _features(n=30, p=8)
  y = rng.normal(size=30)
  lam = 0.7
  pred = probe.ridge_predictions(x[:20], y[:20], x[20:], (lam,))[0]
  mu = x[:20].mean(0)
  scale = np.sqrt(np.mean(np.sum((x[:20] - mu) ** 2, axis=1)))
  z, zt = (x[:20] - mu) / scale, (x[20:] - mu) / scale
  p = x.shape[1]
  # min |y - b - Z beta|^2 + lam |beta|^2, Z centred and scaled to a mean squared row norm of 1
  beta = np.linalg.solve(z.T @ z + lam * np.eye(p), z.T @ (y[:20] - y[:20].mean()))
  np.testing.assert_allclose(pred, zt @ beta + y[:20].mean(), rtol=1e-8, atol=1e-10)
  assert probe.r2_score(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0])) == 1.0
  assert math.isnan(probe.r2_score(np.ones(4), np.zeros(4)))


def _box(x, y, length=4.5, width=1.9):
  return [x, y, 0.0, length, width, 1.6, 0.0]


def test_agent_state_of_a_straight_road():
  line = np.stack([np.linspace(-20, 100, 121), np.zeros(121)], -1)
  boxes = [
    _box(20.0, 0.3),  # lead, gap 20 - 2.25
    _box(35.0, 0.0),  # behind the lead
    _box(-5.0, 0.1),  # behind the ego: not a lead
    _box(10.0, 3.5),  # next lane, left
    _box(5.0, -3.4),  # next lane, right, nearer
    _box(15.0, 8.0),  # two lanes over: neither
    _box(12.0, -6.0, 0.6, 0.6),  # pedestrian
    _box(40.0, 0.0, 0.6, 0.6),  # a pedestrian beyond x_max
  ]
  names = ["vehicle"] * 6 + ["pedestrian"] * 2
  s = probe.agent_state(np.array(boxes), names, line)
  assert s["lead_present"] == 1.0 and s["lead_gap"] == pytest.approx(17.75)
  assert s["adjacent_present"] == 1.0
  assert (s["adjacent_x"], s["adjacent_abs_y"]) == pytest.approx((5.0, 3.4))
  assert s["pedestrian_present"] == 1.0
  assert (s["pedestrian_x"], s["pedestrian_abs_y"]) == pytest.approx((12.0, 6.0))
  empty = probe.agent_state(np.zeros((0, 7)), [], line)
  assert empty["lead_present"] == empty["adjacent_present"] == empty["pedestrian_present"] == 0.0
  assert math.isnan(empty["lead_gap"]) and math.isnan(empty["pedestrian_x"])
  no_route = probe.agent_state(np.array(boxes), names, None)
  assert math.isnan(no_route["lead_present"]) and no_route["pedestrian_present"] == 1.0


def test_the_ego_lane_bends_with_the_road():
  """On a left bend of radius 40 m a car 25 m along the lane sits 7.6 m to the left: a straight
  corridor would miss it; the centerline finds it, and the gap is measured along the lane."""
  r = 40.0
  a = np.linspace(-0.5, 2.0, 400)
  bend = np.stack([r * np.sin(a), r * (1 - np.cos(a))], -1)
  a_car = 25.0 / r
  car = _box(r * np.sin(a_car), r * (1 - np.cos(a_car)))
  s = probe.agent_state(np.array([car]), ["vehicle"], bend)
  assert s["lead_present"] == 1.0 and s["adjacent_present"] == 0.0
  assert s["lead_gap"] == pytest.approx(25.0 - 2.25, abs=0.02)
  straight = np.stack([np.linspace(-20, 100, 50), np.zeros(50)], -1)
  assert probe.agent_state(np.array([car]), ["vehicle"], straight)["lead_present"] == 0.0


def test_light_state_takes_the_first_connector_on_the_ego_lane():
  line = np.stack([np.linspace(-20, 100, 121), np.zeros(121)], -1)
  along = lambda x0, x1: np.stack([np.linspace(x0, x1, 11), np.zeros(11)], -1)  # noqa: E731
  crossing = np.stack([np.full(11, 18.0), np.linspace(-15, 15, 11)], -1)
  paths = {
    "ahead": along(20, 30),
    "far": along(50, 60),
    "cross": crossing,
    "passed": along(-15, -3),
  }
  s = probe.light_state(paths, ["ahead"], line)
  assert s == {"light_present": 1.0, "light_red": 1.0}
  s = probe.light_state(paths, ["cross", "passed"], line)  # only other lanes' lights are red
  assert s == {"light_present": 1.0, "light_red": 0.0}
  s = probe.light_state({"far": paths["far"], "cross": crossing}, ["far"], line)
  assert s["light_present"] == 0.0 and math.isnan(s["light_red"])  # beyond x_max = 32 m
  inside = probe.light_state({"here": along(-5, 8)}, [], line)  # the ego is on it
  assert inside == {"light_present": 1.0, "light_red": 0.0}


def test_region_and_lines():
  with pytest.raises(ValueError, match="x_min < x_max"):
    probe.ProbeRegion(x_min=5.0, x_max=1.0)
  rows = {
    "present": {
      "lead_gap": {"r2": 0.5, "low": 0.4, "high": 0.6, "tokens": 10, "logs": 2, "varying_logs": 2},
      "light_red": {
        "r2": None,
        "note": "constant (0): R^2 undefined",
        "tokens": 9,
        "logs": 2,
        "varying_logs": 0,
      },
    }
  }
  lines = probe.probe_lines(rows)
  assert lines[0].startswith("probe: present lead_gap") and "+0.500 [+0.400, +0.600]" in lines[0]
  assert all(line.startswith("probe: ") for line in lines) and "constant" in lines[1]
