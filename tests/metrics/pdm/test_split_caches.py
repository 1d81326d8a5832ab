"""A split's metric caches: built once, reused, refused and rebuilt when stale."""

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import split_caches


def test_metric_cache_reused_and_route_centerline(world, test_split, human_scores):
  # `human_scores` scored the split, building its caches: here they are only reused.
  _, paths = world
  _, loader = test_split
  report = split_caches.build_metric_caches(loader, version="v2", paths=paths, progress=False)
  assert report.built == 0 and report.reused == len(loader.tokens) and not report.failed
  token = loader.tokens[0]
  cache = report.load(token)
  assert cache.version == "v2" and cache.num_steps == 41
  assert report.files[token] == split_caches.cache_file(report.root, cache.log_name, token)
  # The centerline passes under the ego and along the logged future.
  from drivefuture_jax.geometry import local_to_global
  from drivefuture_jax.metrics.pdm import geometry

  fut = local_to_global(cache.human_future, cache.ego_state[:3])
  _, dist = geometry.polyline_project(
    cache.centerline, np.vstack([cache.ego_state[None, :2], fut[:, :2]])
  )
  assert dist.max() < 1.0, dist


def test_metric_cache_of_an_older_format_is_refused_and_rebuilt(world, test_split):
  from drivefuture_jax.metrics.pdm import metric_cache

  _, paths = world
  _, loader = test_split
  token = loader.tokens[0]
  report = split_caches.build_metric_caches(loader, version="v2", paths=paths, progress=False)
  path = report.files[token]
  # The same cache without its format stamp, as caches of format 1 were written.
  with np.load(path) as data:
    arrays = {k: data[k] for k in data.files if k != "format"}
  np.savez_compressed(path, **arrays)
  assert metric_cache.cache_format(path) == 1
  with pytest.raises(ValueError, match=f"{token}.npz: metric cache of format 1.*rebuild"):
    metric_cache.load_metric_cache(path)
  again = split_caches.build_metric_caches(loader, version="v2", paths=paths, progress=False)
  assert (again.stale, again.built, again.reused) == (1, 1, len(loader.tokens) - 1)
  assert metric_cache.cache_format(path) == metric_cache.CACHE_FORMAT
  assert again.load(token).token == token
