"""Metric-cache files: a saved cache loads back and scores the same."""

from drivefuture_jax.metrics.pdm import cache_builder, metric_cache, scorer, toy_scene


def test_cache_save_load_roundtrip(tmp_path):
  cache = cache_builder.build_metric_cache(
    toy_scene.straight_road_inputs(red_light_x=(20.0, 25.0)), radius=60.0
  )
  path = tmp_path / "toy_log" / f"{cache.token}.npz"
  metric_cache.save_metric_cache(cache, path)
  loaded = metric_cache.load_metric_cache(path)
  loaded.validate()
  poses = toy_scene.constant_velocity_poses(9.0)[None]
  a = scorer.score(cache, poses)
  b = scorer.score(loaded, poses)
  assert a["score"][0] == b["score"][0]
  assert loaded.token == cache.token and loaded.version == "v2"
