"""One tiny synthetic world (2 logs + 1 hard log, small images) per session, its test split and
the human trajectories scored on it: shared by the split-scoring, split-cache, route and
scene-input tests (the world's metric caches are built once, by `human_scores`)."""

import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.metrics.pdm import split_scoring
from tests.metrics.pdm.synthetic_world import scene_predictions


@pytest.fixture(scope="session")
def world(tmp_path_factory):
  root = tmp_path_factory.mktemp("world")
  generate(
    root,
    num_logs=2,
    seed=3,
    image_size=(64, 36),
    frames_per_log=24,
    num_hard_logs=1,
    groups_per_log=2,
    pairs_per_group=2,
  )
  paths = NavsimPaths.of_world(root)
  return root, paths


@pytest.fixture(scope="session")
def test_split(world):
  _, paths = world
  split = resolve_split("synthetic_test", paths)
  return split, split.scene_loader(paths, sensors=False)


@pytest.fixture(scope="session")
def human_scores(world, test_split, tmp_path_factory):
  _, paths = world
  split, loader = test_split
  out = tmp_path_factory.mktemp("human")
  return split_scoring.score_predictions(
    split, scene_predictions(loader), metric="epdms", output_dir=out, paths=paths, progress=False
  ), out
