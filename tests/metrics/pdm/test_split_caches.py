"""A split's metric caches: built once, reused, refused and rebuilt when stale."""

import dataclasses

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


def test_default_workers_are_the_usable_cpus_and_pay_for_their_start(monkeypatch):
  monkeypatch.setattr(split_caches.os, "sched_getaffinity", lambda pid: {0, 3, 5})
  monkeypatch.setattr(split_caches.os, "cpu_count", lambda: 64)  # the affinity mask wins
  assert split_caches.default_workers() == 3
  per = split_caches.MIN_TASKS_PER_WORKER
  assert split_caches.default_workers(10 * per) == 3
  assert split_caches.default_workers(2 * per) == 2
  assert split_caches.default_workers(per - 1) == 1  # a few caches: this process builds them
  assert split_caches.default_workers(0) == 1
  monkeypatch.delattr(split_caches.os, "sched_getaffinity")  # platforms without affinity
  assert split_caches.default_workers() == 64
  monkeypatch.setattr(split_caches.os, "cpu_count", lambda: None)
  assert split_caches.default_workers() == 1


def test_metric_caches_without_a_worker_count_size_the_pool_by_the_work(
  world, test_split, monkeypatch, tmp_path
):
  """workers=None asks `default_workers` with the number of caches still to build."""
  asked = []
  monkeypatch.setattr(split_caches, "default_workers", lambda tasks=None: asked.append(tasks) or 1)
  paths = dataclasses.replace(world[1], navsim_exp_root=tmp_path / "exp")
  _, loader = test_split
  tokens = loader.tokens[:2]
  report = split_caches.build_metric_caches(
    loader, version="v2", paths=paths, tokens=tokens, progress=False
  )
  assert sorted(report.files) == sorted(tokens) and asked == [2]
  split_caches.build_metric_caches(loader, version="v2", paths=paths, tokens=tokens, progress=False)
  assert asked == [2, 0]  # all reused
