"""Trajectory statistics (the model's normalisation): the formula, the file, the named sources."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivefuture_jax.data import stats
from drivefuture_jax.runs.configs import load_config

ROOT = Path(__file__).resolve().parents[2]


def test_trajectory_stats_formula_and_file(tmp_path):
  rng = np.random.default_rng(0)
  traj = np.cumsum(rng.normal([2.0, 0.1, 0.0], [0.5, 0.2, 0.01], (5, 8, 3)), axis=1)
  got = stats.stats_from_trajectories(traj, split="x")
  steps = [
    traj[s, 0, :2] if k == 0 else traj[s, k, :2] - traj[s, k - 1, :2]
    for s in range(5)
    for k in range(8)
  ]
  np.testing.assert_allclose(got.mean, np.mean(steps, axis=0), rtol=1e-10)
  np.testing.assert_allclose(got.std, np.std(steps, axis=0), rtol=1e-10)
  path = stats.write_stats(got, tmp_path / "s.json")
  assert stats.load_stats(path) == got
  assert stats.resolve_stats(str(path)) == got
  assert stats.resolve_stats("navtrain") == stats.NAVTRAIN_STATS
  config = load_config(ROOT / "configs" / "navtrain.py")
  assert stats.NAVTRAIN_STATS.mean == tuple(config.model.traj_mean)
  assert stats.NAVTRAIN_STATS.std == tuple(config.model.traj_std)
  with pytest.raises(ValueError, match="feature cache"):
    stats.resolve_stats("")
  with pytest.raises(stats.StatsFileError, match="does not exist"):
    stats.load_stats(tmp_path / "absent.json")
  (tmp_path / "bad.json").write_text('{"traj_mean": [1]}')
  with pytest.raises(stats.StatsFileError, match="malformed"):
    stats.load_stats(tmp_path / "bad.json")
