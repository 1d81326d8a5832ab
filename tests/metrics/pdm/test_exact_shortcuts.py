"""Shortcuts of the metric-cache build and the scorer against what they replace, bit for bit.

Each shortcut computes a value GEOS, numpy or a per-item loop computed before (a polygon
centroid, a line projection, a nearest lane pose, a closure test) or skips work that provably
changes nothing (a shorter path, fewer candidate segments or contact pairs); random inputs,
degenerate and far-from-origin ones included, must give identical numbers.
"""

import numpy as np
import pytest
import shapely

from drivefuture_jax.geometry import box_corners, nuplan_box_corners
from drivefuture_jax.metrics.pdm import (
  cache_builder,
  geometry,
  pdm_closed,
  reactive,
  toy_scene,
)


def _polylines(rng, count):
  """Arcs far from the origin, random walks and grid walks with repeated vertices."""
  out = []
  for i in range(count):
    m = int(rng.integers(2, 300))
    if i % 3 == 0:
      radius = rng.uniform(10, 80)
      h = rng.uniform(-3, 3) + np.arange(m) * rng.uniform(0.2, 2) / radius
      line = np.stack([radius * np.sin(h), -radius * np.cos(h)], -1) + rng.uniform(-5e5, 5e5, 2)
    elif i % 3 == 1:
      line = np.cumsum(rng.normal(0, 1, (m, 2)), 0) * rng.uniform(0.1, 5)
    else:
      line = np.round(np.cumsum(rng.uniform(0, 1, (m, 2)), 0) * 2) / 2
      line[rng.integers(0, m)] = line[rng.integers(0, m)]
    out.append(line)
  return out


def test_box_centroids_equal_geos():
  rng = np.random.default_rng(0)
  for offset in (0.0, 1e3, 6e5, 4e6):
    boxes = np.c_[
      offset + rng.uniform(-100, 100, (2000, 2)),
      rng.uniform(-7, 7, 2000),
      rng.uniform(0.0, 20, 2000),
      rng.uniform(0.0, 5, 2000),
    ]
    boxes[::17, 3] = 0.0  # degenerate boxes take GEOS's own path
    boxes[::23, 4] = 0.0
    boxes[::29, 3] *= -1.0
    boxes[::5, 2] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], len(boxes[::5]))
    polygons = shapely.polygons(nuplan_box_corners(*boxes.T))
    expect = shapely.get_coordinates(shapely.centroid(polygons))
    got = geometry.box_centroids(boxes.reshape(40, 50, 5)).reshape(-1, 2)
    np.testing.assert_array_equal(got, expect)


def test_quad_centroids_of_moved_boxes_equal_geos():
  """PDM-Closed's forecast polygons: `box_corners` moved along a velocity, both orientations."""
  rng = np.random.default_rng(1)
  for offset in (0.0, 6e5, 4e6):
    boxes = np.c_[
      offset + rng.uniform(-100, 100, (500, 2)),
      rng.uniform(-7, 7, 500),
      rng.uniform(0.0, 20, 500),
      rng.uniform(0.0, 5, 500),
    ]
    boxes[::13, 4] = 0.0
    corners = box_corners(*boxes.T)
    corners[::3] = corners[::3, ::-1]  # clockwise rings
    moved = corners[None] + np.arange(0, 41, 2)[:, None, None, None] * 0.1 * rng.normal(
      0, 8, (1, 500, 1, 2)
    )
    expect = shapely.get_coordinates(shapely.centroid(shapely.polygons(moved.reshape(-1, 4, 2))))
    got = geometry.quad_centroids(moved).reshape(-1, 2)
    np.testing.assert_array_equal(got, expect)


def test_nearest_poses_equal_nearest_pose():
  rng = np.random.default_rng(1)
  for line in _polylines(rng, 90):
    points = line[rng.integers(0, len(line), 12)] + rng.normal(0, 2, (12, 2))
    points[:3] = line[rng.integers(0, len(line), 3)]
    s, q, h, d = reactive.nearest_poses(line, points)
    for j, point in enumerate(points):
      es, eq, eh, ed = reactive.nearest_pose(line, point)
      assert (es, eh, ed) == (s[j], h[j], d[j])
      np.testing.assert_array_equal(eq, q[j])


def test_polyline_project_equals_every_segment():
  rng = np.random.default_rng(2)
  for line in _polylines(rng, 60):
    if len(line) < 20:
      continue
    points = line[rng.integers(0, len(line), (5, 30))]
    points = points + rng.normal(0, rng.choice([0.2, 2.0, 20.0]), points.shape)
    along, dist = geometry.polyline_project(line, points)
    a, ab = line[:-1], np.diff(line, axis=0)
    seg_len2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(np.sum(ab * ab, axis=-1)))])
    flat = points.reshape(-1, 2)
    every = np.broadcast_to(np.arange(len(a)), (len(flat), len(a)))
    e_along, e_dist = geometry._project_on_segments(flat, a, ab, cum, seg_len2, every)
    np.testing.assert_array_equal(along.reshape(-1), e_along)
    np.testing.assert_array_equal(dist.reshape(-1), e_dist)


def test_ring_closure_test_equals_allclose():
  rng = np.random.default_rng(3)
  for _ in range(5000):
    a = rng.choice([0.0, 1e-9, 1.0, 1e5, 1e6]) * rng.normal(size=2)
    b = a + rng.choice([0.0, 1e-12, 1e-9, 1e-8, 1e-6, 1e-3, 1.0]) * rng.normal(size=2)
    if rng.random() < 0.05:
      b[0] = rng.choice([np.inf, -np.inf, np.nan])
    assert geometry._allclose(a, b) == np.allclose(a, b)


@pytest.mark.parametrize("red_light", [False, True])
def test_lead_search_projections_equal_full_paths(red_light):
  """The cut paths of PDM-Closed's lead search give GEOS's progress on the whole path."""
  rng = np.random.default_rng(4)
  agents = [
    dict(
      x=float(rng.uniform(-40, 150)),
      y=float(rng.choice([0.0, 3.5])),
      heading=float(rng.uniform(-0.3, 0.3)),
      vx=float(rng.uniform(-3, 12)),
      length=float(rng.uniform(0.5, 15)),
      track_id=f"t{i}",
      name="vehicle" if i % 4 else "czone_sign",
    )
    for i in range(25)
  ]
  kwargs = dict(red_light_x=(60.0, 65.0), intersection_x=(60.0, 80.0)) if red_light else {}
  inputs = toy_scene.straight_road_inputs(agents=agents, **kwargs)
  cache = cache_builder.build_metric_cache(inputs)
  boxes, vel = cache.agent_boxes[0], cache.agent_velocity[0]
  present = np.ones(len(boxes), dtype=bool)
  red = [(i, p.polygon) for i, p in enumerate(inputs.map_polygons) if p.kind == "lane_connector"]
  obs = pdm_closed.closed_loop_observation(
    cache.ego_state, boxes, vel, cache.agent_class, present, red
  )
  # A curved centerline, so the cut and the chunk boxes are exercised off the straight road.
  s = np.linspace(0.0, 300.0, 301)
  centerline = np.stack([s - 50.0, 0.002 * (s - 50.0) ** 2 * (s > 50)], -1)
  gen = pdm_closed.PDMClosedGenerator(centerline, cache.ego_state, obs, speed_limit=10.0)
  pairs = 0
  for k in range(obs.polygons.shape[0]):
    # The lead search's candidates: objects meeting a path's corridor at the sample.
    owner, cand = obs.trees[k].query(gen.corridors, predicate="intersects")
    pairs += len(cand)
    got = gen._locate(k, owner, cand)
    expect = shapely.line_locate_point(gen.linestrings[owner], obs.centroids[k, cand])
    np.testing.assert_array_equal(got, expect)
  assert pairs > 50
  assert any(line is not full for line, full in zip(gen._cut_lines, gen.linestrings, strict=True))
