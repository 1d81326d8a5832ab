"""Metric-cache files: a saved cache loads back equal, scores the same, and a damaged file is
refused with its path."""

import dataclasses

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import cache_builder, metric_cache, scorer, toy_scene


@pytest.fixture(scope="module")
def cache():
  return cache_builder.build_metric_cache(
    toy_scene.straight_road_inputs(red_light_x=(20.0, 25.0)), radius=60.0
  )


def _assert_equal(a, b, where=""):
  if dataclasses.is_dataclass(a):
    for f in dataclasses.fields(a):
      _assert_equal(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
  elif isinstance(a, np.ndarray):
    assert a.dtype == np.asarray(b).dtype, where
    np.testing.assert_array_equal(a, b, err_msg=where)
  else:
    assert a == b, where


def test_cache_save_load_roundtrip(cache, tmp_path):
  path = tmp_path / "toy_log" / f"{cache.token}.npz"
  metric_cache.save_metric_cache(cache, path)
  loaded = metric_cache.load_metric_cache(path)
  loaded.validate()
  _assert_equal(cache, loaded)  # the sparse raster words included, bit for bit
  assert np.count_nonzero(cache.drivable.interior) > 0
  poses = toy_scene.constant_velocity_poses(9.0)[None]
  a = scorer.score(cache, poses)
  b = scorer.score(loaded, poses)
  assert a["score"][0] == b["score"][0]
  assert loaded.token == cache.token and loaded.version == "v2"


def test_raster_words_outside_their_shape_are_refused(cache, tmp_path):
  path = tmp_path / f"{cache.token}.npz"
  metric_cache.save_metric_cache(cache, path)
  with np.load(path) as data:
    arrays = {k: data[k] for k in data.files}
  assert arrays["lanes.interior.index"].size
  arrays["lanes.interior.index"] = arrays["lanes.interior.index"] + np.uint32(10**8)
  np.savez_compressed(path, **arrays)
  with pytest.raises(ValueError, match=f"{cache.token}.npz: not a readable metric cache"):
    metric_cache.load_metric_cache(path)
