"""The hand-built scenes of the scorer's tests: the poses, agents and map they promise."""

import numpy as np

from drivefuture_jax.metrics.pdm import reactive, toy_scene


def test_constant_velocity_poses_by_hand():
  got = toy_scene.constant_velocity_poses(2.0, 1.0, 0.3)
  t = np.arange(1, 9) * 0.5
  np.testing.assert_array_equal(got, np.stack([2.0 * t, 1.0 * t, np.full(8, 0.3)], -1))
  assert got.shape == (8, 3) and got[-1, 0] == 8.0


def test_straight_road_ego_agents_and_map():
  agent = dict(x=20.0, y=3.5, vx=-4.0, track_id="onc", name="vehicle")
  inputs = toy_scene.straight_road_inputs(
    speed=6.0, agents=[agent], red_light_x=(30.0, 35.0), intersection_x=(60.0, 80.0), origin_x=5.0
  )
  # 4 history frames + 11 future ones at 2 Hz, the current one at index 3 (t = 0).
  assert inputs.current == 3 and len(inputs.ego_poses) == len(inputs.agents) == 14
  t = (np.arange(14) - 3) * 0.5
  np.testing.assert_array_equal(inputs.ego_poses[:, 0], 5.0 + 6.0 * t)
  np.testing.assert_array_equal(inputs.ego_poses[:, 1:], 0.0)
  np.testing.assert_array_equal(inputs.ego_velocity, np.tile([6.0, 0.0], (14, 1)))
  # The agent moves by vx per second from x at t = 0.
  for k, frame in enumerate(inputs.agents):
    np.testing.assert_array_equal(frame.boxes, [[20.0 - 4.0 * t[k], 3.5, 0.0, 4.5, 2.0]])
    assert frame.track_ids.tolist() == ["onc"] and frame.names.tolist() == ["vehicle"]
  kinds = {p.id: (p.kind, p.polygon.bounds) for p in inputs.map_polygons}
  assert kinds["rb_route"] == ("roadblock", (-50.0, -1.75, 250.0, 1.75))
  assert kinds["inter"] == ("intersection", (60.0, -1.75, 80.0, 5.25))
  assert kinds["77"] == ("lane_connector", (30.0, -1.75, 35.0, 1.75))
  assert inputs.traffic_lights == [[(77, True)]] * 11
  assert inputs.route_roadblock_ids == {"rb_route"} and inputs.speed_limit == 6.0
  # Without options: no agents, lights, intersection or connector.
  plain = toy_scene.straight_road_inputs()
  assert all(len(f.boxes) == 0 for f in plain.agents) and plain.traffic_lights == [[]] * 11
  assert {p.kind for p in plain.map_polygons} == {"roadblock", "lane"}


def test_idm_only_cache_holds_idm_vehicles_on_their_paths():
  paths = [
    np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [3.0, 10.0, 0.0]]),
    np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
  ]
  boxes = [[0.0, 0.0, 0.0, 4.5, 2.0], [1.0, 0.0, 0.0, 4.5, 2.0]]
  cache = toy_scene.idm_only_cache("tok", boxes, paths, [0.0, 1.0], [5.0, 2.0])
  np.testing.assert_allclose(cache.idm_path_length, [5.0 + 6.0, 2.0])
  assert cache.idm_mode.tolist() == [reactive.MODE_IDM] * 2 and not cache.idm_parked.any()
  assert cache.agent_boxes.shape == (41, 2, 5) and cache.agent_valid_raw.all()
  np.testing.assert_array_equal(cache.agent_boxes[40], boxes)
  np.testing.assert_array_equal(cache.idm_speed, [5.0, 2.0])
