"""PDM-Closed as NAVSIM builds it: paths, observation, leading objects and NAVSIM's quirks.

The agreement with NAVSIM's own code, token by token, is checked on recorded official outputs in
test_navsim_fixtures.py; these tests pin the rules one at a time on hand-built scenes.
"""

from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.interpolate import interp1d

from drivefuture_jax.data.maps import get_map
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.geometry import with_vertex_headings
from drivefuture_jax.metrics.pdm import cache_builder, pdm_closed, scene_inputs, toy_scene
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

from . import navsim_reference as ref

WORLD = Path(__file__).parent / "data" / "navsim_official" / "world_0"

CONFIG = pdm_closed.PDMClosedConfig()


def _ego(speed=10.0, x=0.0, y=0.0, heading=0.0):
  s = np.zeros(11)
  s[:3] = x, y, heading
  s[3] = speed
  return s


def _observation(ego, agents=(), red_lights=()):
  """agents: (x, y, heading, length, width, vx, vy, class)."""
  a = np.array(agents, dtype=np.float64).reshape(-1, 8)
  return pdm_closed.closed_loop_observation(
    ego, a[:, :5], a[:, 5:7], a[:, 7].astype(np.int64), np.ones(len(a), bool), list(red_lights)
  )


def _straight(length=200.0, step=1.0):
  x = np.arange(-20.0, length, step)
  return np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1)


def test_path_interpolation_is_scipy_interp1d_with_navsim_clipping():
  rng = np.random.default_rng(0)
  xy = np.cumsum(rng.uniform(0.2, 2.0, (30, 2)), axis=0)
  poses = with_vertex_headings(xy)
  poses = np.concatenate([poses[:10], poses[9:]])  # a repeated joint vertex, as lanes concatenate
  path = pdm_closed.Path(poses)
  unwrapped = poses.copy()
  unwrapped[:, 2] = np.unwrap(unwrapped[:, 2])
  d = rng.uniform(-5, path.length + 5, 200)
  expect = interp1d(path.progress, unwrapped, axis=0)(np.clip(d, 1e-5, path.length))
  expect[:, 2] = np.arctan2(np.sin(expect[:, 2]), np.cos(expect[:, 2]))
  np.testing.assert_array_equal(path.interpolate(d), expect)


def test_parallel_paths_shift_along_vertex_headings():
  poses = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, np.pi / 2], [10.0, 10.0, np.pi / 2]])
  left = pdm_closed.parallel_path(poses, 1.0)
  np.testing.assert_allclose(left[:, :2], [[0, 1], [9, 0], [9, 10]], atol=1e-12)
  np.testing.assert_array_equal(left[:, 2], poses[:, 2])


def test_corridor_uses_only_path_vertices_inside_the_window():
  path = pdm_closed.Path(_straight(step=4.0))
  line = path.substring(21.0, 50.0)  # vertices at progress 24 ... 48 (x = 4 ... 28)
  np.testing.assert_array_equal(shapely.get_coordinates(line)[[0, -1], 0], [4.0, 28.0])
  short = path.substring(21.0, 23.0)  # no vertex inside: shapely's substring
  np.testing.assert_allclose(shapely.get_coordinates(short)[:, 0], [1.0, 3.0])


def test_first_step_brakes_as_hard_as_idm_allows():
  # NAVSIM never fills step 0's leading object, so step 1 follows a lead at progress 0.
  gen = pdm_closed.PDMClosedGenerator(_straight(), _ego(10.0), _observation(_ego(10.0)))
  gen.proposals()
  np.testing.assert_allclose(gen.velocity[:, 1], 10.0 - CONFIG.decel_max * CONFIG.dt)
  np.testing.assert_allclose(gen.progress[:, 1], gen.progress[:, 0] + 10.0 * CONFIG.dt)
  # Step 2 searches: nothing ahead, the path end leads.
  np.testing.assert_allclose(gen.lead[:, 2, 0], gen.paths[0].length)
  np.testing.assert_allclose(gen.lead[:, 2, 2], PACIFICA.length / 2)


def test_first_pose_is_the_ego_projected_onto_the_path():
  ego = _ego(5.0, x=3.0, y=0.4, heading=0.1)
  poses = pdm_closed.PDMClosedGenerator(_straight(), ego, _observation(ego)).proposals()
  np.testing.assert_allclose(poses[0, 0], [3.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(poses[5, 0], [3.0, -1.0, 0.0], atol=1e-12)  # the -1 m path
  np.testing.assert_allclose(poses[10, 0], [3.0, 1.0, 0.0], atol=1e-12)


def test_lead_record_is_shared_by_the_proposals_of_a_path():
  # A lead vehicle 30 m ahead at 4 m/s: every proposal of the centre path has it ahead, so each
  # writes progress and speed; the rear length stays 0 (never set for an object lead).
  ego = _ego(10.0)
  obs = _observation(ego, [(35.0, 0.0, 0.0, 4.0, 2.0, 4.0, 0.0, 0)])
  gen = pdm_closed.PDMClosedGenerator(_straight(), ego, obs)
  gen.proposals()
  rows = gen.path_of == 0
  np.testing.assert_allclose(gen.lead[rows, 2, 1], 4.0)
  np.testing.assert_array_equal(gen.lead[rows, 2, 2], 0.0)
  # Step 2 reads the forecast of 0.2 s (the lead 0.8 m further) against the poses of step 1.
  gap = 35.8 - 2.0 - (gen.poses[rows, 1, 0] + PACIFICA.rear_axle_to_center + PACIFICA.length / 2)
  np.testing.assert_allclose(gen.lead[rows, 2, 0], gen.progress[rows, 1] + gap, atol=1e-9)


def test_red_light_stops_pdm_closed_and_keeps_the_last_speed_field():
  ego = _ego(8.0)
  red = ("c1", shapely.box(30.0, -1.75, 35.0, 1.75))
  gen = pdm_closed.PDMClosedGenerator(_straight(), ego, _observation(ego, red_lights=[red]))
  poses = gen.proposals()
  front = poses[:5, -1, 0] + PACIFICA.rear_axle_to_center + PACIFICA.length / 2
  assert (front < 30.0).all()  # the centre path stops before the connector
  # A red light leads at the speed the shared record already holds (0 here: never set).
  np.testing.assert_array_equal(gen.lead[:5, 2, 1], 0.0)


def test_collided_objects_never_lead():
  ego = _ego(10.0)
  obs = _observation(ego, [(2.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0, 0)])  # overlapping the ego
  assert obs.collided.tolist() == [True]
  gen = pdm_closed.PDMClosedGenerator(_straight(), ego, obs)
  gen.proposals()
  np.testing.assert_allclose(gen.lead[:, 2, 0], gen.paths[0].length)


def test_observation_moves_agents_along_their_heading_and_limits_counts():
  ego = _ego(0.0)
  agents = [(10.0 + i, 20.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1) for i in range(30)]  # pedestrians
  agents.append((-10.0, 5.0, np.pi, 4.0, 2.0, 3.0, 0.0, 0))  # driving backwards (v against h)
  obs = _observation(ego, agents)
  assert sum(t.isdigit() for t in obs.tokens) == 1 + CONFIG.max_pedestrians
  vehicle = int(np.flatnonzero(obs.agent_index == 30)[0])
  np.testing.assert_allclose(obs.dxy[vehicle], [3.0, 0.0], atol=1e-12)  # reversed heading
  c0 = shapely.get_coordinates(obs.centroids[0, vehicle])[0]
  c1 = shapely.get_coordinates(obs.centroids[1, vehicle])[0]
  np.testing.assert_allclose(c1 - c0, [0.6, 0.0], atol=1e-9)  # sample 1 = 0.2 s


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_metric_cache_holds_the_extended_trajectory(version):
  inputs = toy_scene.straight_road_inputs(
    agents=[dict(x=40.0, y=0.0, vx=5.0, track_id="lead")], red_light_x=(90.0, 95.0)
  )
  cache = cache_builder.build_metric_cache(inputs, version=version, radius=70.0)
  assert cache.pdm_closed_poses.shape == (CONFIG.trajectory_poses + 1, 3)
  assert np.all(np.diff(cache.pdm_closed_poses[:, 0]) >= -1e-9)


# ---------------------------------------------------------------------------------------------
# Against the independent per-proposal reference (tests/metrics/pdm/navsim_reference.py)


def _toy_scenes():
  yield toy_scene.straight_road_inputs()
  yield toy_scene.straight_road_inputs(speed=6.0, red_light_x=(30.0, 35.0))
  yield toy_scene.straight_road_inputs(
    agents=[
      dict(x=25.0, y=0.0, vx=3.0, track_id="lead"),
      dict(x=12.0, y=-1.2, vx=0.0, track_id="cone", name="traffic_cone", length=0.5, width=0.5),
      dict(x=40.0, y=3.5, heading=np.pi, vx=-8.0, track_id="oncoming"),
      dict(x=18.0, y=1.0, vx=-1.0, vy=0.5, track_id="backwards"),
    ],
    red_light_x=(70.0, 75.0),
    lane_speed_limit=12.0,
  )
  yield toy_scene.straight_road_inputs(
    speed=3.0, agents=[dict(x=3.0, y=0.2, track_id="overlapping"), dict(x=9.0, y=0.0, track_id="b")]
  )


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_builder_pdm_closed_equals_reference_on_toy_scenes(version):
  for inputs in _toy_scenes():
    cache = cache_builder.build_metric_cache(inputs, version=version, radius=70.0)
    expect = ref.pdm_closed_trajectory(inputs, cache)
    np.testing.assert_allclose(cache.pdm_closed_poses, expect, atol=1e-9, rtol=0)


def test_builder_pdm_closed_equals_reference_on_the_synthetic_world():
  paths = NavsimPaths(openscene_data_root=WORLD / "openscene", nuplan_maps_root=WORLD / "maps")
  split = resolve_split(WORLD / "openscene" / "splits" / "synthetic_hard_two_stage.yaml", paths)
  loader = split.scene_loader(paths, sensors=False)
  tokens = loader.tokens[::3]
  assert any(loader.get_scene(t).is_synthetic for t in tokens)
  for token in tokens:
    scene = loader.get_scene(token)
    inputs = scene_inputs.scene_inputs(
      scene, get_map(scene.metadata.map_name, paths.nuplan_maps_root)
    )
    cache = cache_builder.build_metric_cache(inputs, version="v2")
    expect = ref.pdm_closed_trajectory(inputs, cache)
    np.testing.assert_allclose(cache.pdm_closed_poses, expect, atol=1e-9, rtol=0, err_msg=token)


def test_path_set_interpolates_each_path_as_its_own_path():
  rng = np.random.default_rng(1)
  paths = []
  for _ in range(3):
    xy = np.cumsum(rng.uniform(0.2, 2.0, (int(rng.integers(2, 40)), 2)), axis=0)
    paths.append(pdm_closed.Path(with_vertex_headings(xy)))
  which = rng.integers(0, 3, 500)
  d = rng.uniform(-2, 90, 500)
  got = pdm_closed.PathSet(paths).interpolate(which, d)
  for i, path in enumerate(paths):
    np.testing.assert_array_equal(got[which == i], path.interpolate(d[which == i]))
