"""Evaluation's pieces that need no trained model: baselines, per-token noise, output identity."""

import csv
import pathlib

import jax
import numpy as np
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.metrics.pdm.split_scoring import score_predictions
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.evaluation import (
  BASELINES,
  baseline_trajectories,
  check_output_identity,
  endpoint_spread,
  evaluate_planner,
  scene_ego_inputs,
  spread_summary,
  token_keys,
)
from tests.conftest import tiny_config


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


def test_a_baseline_reads_the_logs_and_builds_no_feature_cache(tiny_world, tmp_path, monkeypatch):
  """Baselines plan from the logs' ego status: no feature cache folder appears, and every
  token's scores equal those of the same baseline planned from a feature cache's entries."""
  for k, v in tiny_world.items():
    monkeypatch.setenv(k, v)
  monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path / "exp"))
  config = tiny_config()
  paths = NavsimPaths.from_env()
  split = "synthetic_test"
  out = tmp_path / "cv"
  summary = evaluate_planner(
    config, split, out, baseline="constant_velocity", num_plots=1, progress=False, workers=1
  )
  assert sorted(p.name for p in (tmp_path / "exp").iterdir()) == ["metric_cache"]
  assert not (tmp_path / "exp" / "training_cache").exists()
  assert "feature_cache_skipped" not in summary
  assert (
    len(summary["outputs"]["plots"]) == 1
    and pathlib.Path(summary["outputs"]["plots"][0]).stat().st_size > 0
  )
  planned = np.load(out / "proposals.npz")
  assert planned["proposals"].shape == (len(planned["tokens"]), 1, 8, 3)
  assert summary["human_spread_m"] > 0 and "proposal_spread_m" not in summary  # one proposal

  # the feature cache's path: the same inputs, the same trajectories, the same scores
  cache = open_feature_cache(config, split, paths=paths, progress=False)
  assert sorted(cache.tokens) == sorted(planned["tokens"].tolist())
  loader = resolve_split(split, paths).scene_loader(paths, sensors=False)
  inputs = scene_ego_inputs(loader, cache.tokens)
  for i, token in enumerate(cache.tokens):
    entry = cache[token]
    for key in ("ego_motion", "trajectory", "has_trajectory"):
      np.testing.assert_array_equal(inputs[key][i], entry[key], err_msg=f"{token} {key}")
  from_cache = {
    k: np.stack([np.asarray(cache[t][k]) for t in cache.tokens])
    for k in ("ego_motion", "trajectory", "has_trajectory")
  }
  for name in BASELINES:
    trajs = baseline_trajectories(name, from_cache).astype(np.float32)
    reference = score_predictions(
      split,
      dict(zip(cache.tokens, trajs, strict=True)),
      output_dir=tmp_path / f"ref_{name}",
      workers=1,
      progress=False,
    )
    got = (
      summary
      if name == "constant_velocity"
      else evaluate_planner(
        config, split, tmp_path / name, baseline=name, num_plots=0, progress=False, workers=1
      )
    )
    assert got["score"] == reference["score"], name
    rows = lambda folder: sorted(
      csv.DictReader((folder / "scores.csv").open()), key=lambda r: r["token"]
    )
    assert rows(tmp_path / f"ref_{name}") == rows(
      out if name == "constant_velocity" else tmp_path / name
    )
  assert reference["score"] > 0.5  # human: the comparison is not between empty score files


def test_endpoint_spread_is_the_rms_distance_of_the_endpoints_from_their_mean():
  traj = np.zeros((2, 4, 8, 3))
  traj[0, :, -1, :2] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]  # all 1 m from 0
  traj[1, :, -1, 0] = [0.0, 0.0, 0.0, 4.0]  # mean 1: distances 1, 1, 1, 3 -> sqrt(12 / 4)
  traj[1, :, :-1] = 100.0  # only the endpoint counts
  np.testing.assert_allclose(endpoint_spread(traj), [1.0, np.sqrt(3.0)])
  human = traj[1]
  planned = {
    "proposals": traj,
    "human": np.concatenate([human, np.full((1, 8, 3), 50.0)]),
    "has_human": np.array([True, True, True, True, False]),  # the last has no logged future
  }
  got = spread_summary(planned)
  np.testing.assert_allclose(got["proposal_spread_m"], (1.0 + np.sqrt(3.0)) / 2)
  np.testing.assert_allclose(got["human_spread_m"], np.sqrt(3.0))
  assert spread_summary({"proposals": traj[:, :1]}) == {}  # one proposal: no spread


def test_bev_raster_planner_trains_and_evaluates_from_a_raster_cache(
  tiny_world, tmp_path, monkeypatch
):
  """model.perception=bev_raster end to end: its feature cache holds rasters and no JPEG, the
  planner trains on it and evaluate_planner scores its proposals."""
  from drivefuture_jax.runs.training import train

  for k, v in tiny_world.items():
    monkeypatch.setenv(k, v)
  monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path / "exp"))
  config = tiny_config(["model.perception='bev_raster'", "train.epochs=1"])
  train(config, tmp_path / "run", progress=False, max_steps=2)
  (cache_dir,) = (tmp_path / "exp" / "training_cache").iterdir()
  entry = np.load(next(cache_dir.glob("*/*.npz")))
  assert "raster" in entry.files and "jpeg_data" not in entry.files
  summary = evaluate_planner(
    config,
    "synthetic_test",
    tmp_path / "eval",
    workdir=tmp_path / "run",
    num_plots=1,
    progress=False,
    workers=1,
  )
  assert summary["valid"] == summary["tokens"] > 0 and 0.0 <= summary["score"] <= 1.0
  assert summary["proposal_spread_m"] > 0 and summary["human_spread_m"] > 0
  planned = np.load(tmp_path / "eval" / "proposals.npz")
  assert planned["proposals"].shape[1:] == (config.sampler.num_proposals, 8, 3)
