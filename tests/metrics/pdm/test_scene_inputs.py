"""A scene and its map turned into the metric-cache builder's inputs."""

import numpy as np

from drivefuture_jax.data.maps import get_map
from drivefuture_jax.metrics.pdm import cache_builder, scene_inputs


def test_scene_inputs_feed_the_builder(world, test_split):
  _, paths = world
  _, loader = test_split
  scene = loader.get_scene(loader.tokens[1])
  inputs = scene_inputs.scene_inputs(
    scene, get_map(scene.metadata.map_name, paths.nuplan_maps_root)
  )
  kinds = {p.kind for p in inputs.map_polygons}
  assert {"roadblock", "lane", "lane_connector"} <= kinds
  assert "roadblock_connector" not in kinds  # not part of NAVSIM's PDM drivable map
  cache = cache_builder.build_metric_cache(inputs, version="v1")
  assert cache.num_steps == 51 and cache.lane_on_route.any()
  np.testing.assert_allclose(cache.human_future, scene.future_trajectory(8), atol=1e-9)
