"""Vocabulary: k-means correctness and reproducibility, the 10 Hz source trajectories, files."""

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import simulation
from drivefuture_jax.scorer import vocab
from drivefuture_jax.scorer.select import interpolate_to_10hz


def _mixture(seed=0, per_cluster=60, k=5, dim=120, spread=0.05):
  rng = np.random.default_rng(seed)
  means = rng.normal(0, 5, (k, dim))
  labels = np.repeat(np.arange(k), per_cluster)
  points = means[labels] + rng.normal(0, spread, (len(labels), dim))
  perm = rng.permutation(len(points))
  return points[perm], labels[perm], means


def test_kmeans_recovers_the_means_of_a_separated_mixture():
  points, labels, means = _mixture()
  result = vocab.kmeans(points, 5, seed=3)
  # Each true mean has exactly one centre next to it.
  d = np.linalg.norm(result.centres[:, None] - means[None], axis=-1)
  match = d.argmin(axis=1)
  assert sorted(match) == list(range(5))
  # ... and is the mean of that component's points (the sample mean, 0.07 from the true one).
  for c, j in enumerate(match):
    np.testing.assert_allclose(result.centres[c], points[labels == j].mean(0), atol=1e-9)
  # The assignment is the true partition (up to naming).
  for c in range(5):
    assert len(set(labels[result.assignment == c])) == 1
  expected = sum(((points[labels == j] - means[j]) ** 2).sum() for j in range(5))
  assert result.inertia <= expected


def test_kmeans_is_reproducible_with_a_seed():
  points = np.random.default_rng(1).normal(size=(400, 12))
  a = vocab.kmeans(points, 16, seed=7)
  b = vocab.kmeans(points, 16, seed=7)
  c = vocab.kmeans(points, 16, seed=8)
  np.testing.assert_array_equal(a.centres, b.centres)
  np.testing.assert_array_equal(a.assignment, b.assignment)
  assert not np.array_equal(a.centres, c.centres)
  # Lloyd's fixed point: every centre is the mean of its points.
  for j in range(16):
    np.testing.assert_allclose(a.centres[j], points[a.assignment == j].mean(0), atol=1e-9)


def test_kmeans_plusplus_seeds_with_distinct_points():
  points, _, _ = _mixture(per_cluster=20)
  seeds = vocab.kmeans_plusplus(points, 5, np.random.default_rng(0))
  assert len({tuple(np.round(s, 6)) for s in seeds}) == 5


def test_too_few_distinct_trajectories_name_the_fix():
  points = np.repeat(np.eye(3), 10, axis=0)
  with pytest.raises(vocab.VocabularyError, match="smaller --size"):
    vocab.kmeans(points, 4)
  with pytest.raises(vocab.VocabularyError, match="smaller --size"):
    vocab.kmeans(points[:2], 4)


def test_interpolation_matches_the_pdm_simulation_resampling():
  rng = np.random.default_rng(0)
  t = np.arange(1, 9) * 0.5
  poses = np.stack(
    [
      5 * t + rng.normal(0, 0.3, (16, 8)),
      rng.normal(0, 2, (16, 8)),
      rng.uniform(-3.1, 3.1, (16, 8)),
    ],
    -1,
  )
  ours = np.asarray(interpolate_to_10hz(poses))
  ref = simulation.interpolate_poses(poses, np.zeros((16, 3)), num_states=41)[:, 1:]
  assert ours.shape == (16, 40, 3)
  np.testing.assert_allclose(ours[..., :2], ref[..., :2], atol=1e-9)
  np.testing.assert_allclose(np.cos(ours[..., 2]), np.cos(ref[..., 2]), atol=1e-9)
  np.testing.assert_allclose(ours[:, 4::5], np.asarray(poses), atol=1e-9)


def _vocabulary(v=6):
  rng = np.random.default_rng(0)
  t = np.arange(1, 9) * 0.5
  knots = np.stack([rng.uniform(0, 8, (v, 1)) * t, rng.normal(0, 1, (v, 8)), np.zeros((v, 8))], -1)
  return vocab.Vocabulary(
    poses=np.asarray(interpolate_to_10hz(knots)), split="s", seed=1, num_source=50
  )


def test_vocabulary_file_round_trip_and_errors(tmp_path):
  v = _vocabulary()
  assert v.knot_residual < 1e-5
  path = vocab.save_vocabulary(v, tmp_path / "v.npz")
  back = vocab.load_vocabulary(path)
  np.testing.assert_array_equal(back.poses, v.poses)
  assert back.metadata() | {"inertia": 0} == v.metadata() | {"inertia": 0}
  assert back.content_hash() == v.content_hash()
  with pytest.raises(vocab.VocabularyError, match="does not exist.*scorer.vocab"):
    vocab.load_vocabulary(tmp_path / "missing.npz")
  (tmp_path / "bad.npz").write_bytes(b"not a zip")
  with pytest.raises(vocab.VocabularyError, match="bad.npz is unreadable"):
    vocab.load_vocabulary(tmp_path / "bad.npz")
  with pytest.raises(vocab.VocabularyError, match=r"\(V, 40, 3\)"):
    vocab.Vocabulary(poses=np.zeros((3, 8, 3)), split="s", seed=0, num_source=3)


def test_cli_builds_a_vocabulary_of_a_split(tiny_world, monkeypatch, tmp_path, capsys):
  for k, val in tiny_world.items():
    monkeypatch.setenv(k, val)
  out = tmp_path / "vocab.npz"
  assert vocab.main(["--split", "synthetic_train", "--size", "4", "--out", str(out)]) == 0
  v = vocab.load_vocabulary(out)
  assert v.size == 4 and v.split == "synthetic_train" and v.num_source >= 4
  assert v.knot_residual < 1e-4  # centres of 2 Hz logs are piecewise linear
  source = vocab.human_trajectories("synthetic_train")
  assert source.shape == (v.num_source, 40, 3)
  # Every centre lies inside the spread of the human trajectories.
  assert np.all(v.poses[..., 0].max(1) <= source[..., 0].max() + 1e-6)
  assert vocab.main(["--split", "synthetic_train", "--size", "100000", "--out", str(out)]) == 1
  assert "smaller --size" in capsys.readouterr().err
  assert vocab.main(["--split", "no_such_split", "--size", "4", "--out", str(out)]) == 1
