"""Route correction on the synthetic world's maps (conftest.py's `world`)."""

from drivefuture_jax.data.maps import get_map
from drivefuture_jax.metrics.pdm import route


def test_route_correction_prepends_missing_start(world, test_split):
  _, paths = world
  _, loader = test_split
  scene = loader.get_scene(loader.tokens[0])
  graph = route.road_graph(get_map(scene.metadata.map_name, paths.nuplan_maps_root))
  full = list(scene.current_frame.roadblock_ids)
  pose = scene.current_frame.ego_pose
  start, _ = route.current_roadblock_candidates(graph, pose, full)
  assert start == full[0]
  assert route.correct_route(graph, pose, full) == full
  # Dropping the ego's roadblock: the backward search puts it back in front.
  assert route.correct_route(graph, pose, full[1:]) == full
