"""Simulation, geometry, cache storage and submission tests against independent formulas."""

import pickle

import numpy as np
from shapely.geometry import Point, Polygon

from drivefuture_jax.geometry import box_corners
from drivefuture_jax.metrics import submission
from drivefuture_jax.metrics.pdm import (
  cache_builder,
  geometry,
  metric_cache,
  scorer,
  simulation,
  toy_scene,
)


def test_lqr_bicycle_tracks_straight_constant_speed():
  state = np.zeros(11)
  state[3] = 8.0
  poses = toy_scene.constant_velocity_poses(8.0)[None]
  sim = simulation.simulate_local_trajectories(poses, state)
  t = np.arange(41) * 0.1
  np.testing.assert_allclose(sim[0, :, 0], 8.0 * t, atol=0.05)
  np.testing.assert_allclose(sim[0, :, 1], 0.0, atol=1e-6)
  np.testing.assert_allclose(sim[0, :, 3], 8.0, atol=0.05)


def test_lateral_lqr_closed_form_matches_horizon_loop():
  rng = np.random.default_rng(1)
  b, h, dt, wb = 5, 10, 0.1, 3.089
  x0 = rng.normal(size=(b, 3)) * 0.3
  # The tracker linearises around velocities ramped by the longitudinal command.
  v0 = rng.uniform(0, 15, size=b)
  u = rng.normal(size=b) * 0.3
  v = v0[:, None] + u[:, None] * np.arange(h)[None]
  k = rng.normal(size=(b, h)) * 0.05
  a_mat = np.tile(np.eye(3), (b, 1, 1))
  b_mat = np.zeros((b, 3, 1))
  g = np.zeros((b, 3))
  inm = np.zeros((3, 1))
  inm[2] = dt
  for j in range(h):
    s = np.tile(np.eye(3), (b, 1, 1))
    s[:, 0, 1] = v[:, j] * dt
    s[:, 1, 2] = v[:, j] * dt / wb
    aff = np.zeros((b, 3))
    aff[:, 1] = -v[:, j] * k[:, j] * dt
    a_mat = s @ a_mat
    b_mat = s @ b_mat + inm
    g = np.einsum("bij,bj->bi", s, g) + aff
  err = np.einsum("bij,bj->bi", a_mat, x0) + g
  err[:, 1:] = np.arctan2(np.sin(err[:, 1:]), np.cos(err[:, 1:]))
  q = np.diag([1.0, 10.0, 0.0])
  bt_q = np.einsum("bji,jk->bik", b_mat, q)
  inv = -1.0 / (np.einsum("bij,bji->bi", bt_q, b_mat) + 1.0)
  expect = (inv * np.einsum("bij,bj->bi", bt_q, err))[:, 0]
  lin, curv = simulation._lateral_operators(h, dt, wb)
  monomials = np.stack([v0, u, v0 * v0, u * v0, u * u], -1)
  got = simulation._lateral_lqr(
    x0[:, 0],
    x0[:, 1],
    x0[:, 2],
    monomials,
    k @ curv,
    lin,
    horizon_time=h * dt,
    q_lateral=(1.0, 10.0, 0.0),
    r_lateral=1.0,
  )
  np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-12)


def test_raster_point_in_polygon_matches_shapely():
  rng = np.random.default_rng(2)
  ang = np.sort(rng.uniform(0, 2 * np.pi, 12))
  rad = rng.uniform(3, 10, 12)
  star = Polygon(np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1))
  hole = Polygon([(20, 0), (30, 0), (30, 10), (20, 10)], [[(23, 3), (27, 3), (27, 7), (23, 7)]])
  rings = [cache_builder._shapely_rings(p) for p in (star, hole)]
  edges, bbox = geometry.pad_polygons(rings)
  raster = geometry.rasterize_polygons(
    edges, bbox, origin=np.array([-15.0, -15.0]), size=(60, 100), resolution=0.5
  )
  pts = rng.uniform([-12, -12], [32, 12], size=(4000, 2))
  got = geometry.points_in_polygons(raster, pts)
  expect = np.array([[p.covers(Point(*q)) for p in (star, hole)] for q in pts])
  np.testing.assert_array_equal(got, expect)


def test_boxes_intersect_matches_shapely():
  rng = np.random.default_rng(3)
  a = box_corners(*rng.uniform([-3, -3, -3, 1, 1], [3, 3, 3, 5, 3], size=(500, 5)).T)
  b = box_corners(0.0, 0.0, 0.3, 4.0, 2.0)
  got = geometry.boxes_intersect(a, b[None])
  pb = Polygon(b)
  expect = np.array([Polygon(x).intersects(pb) for x in a])
  np.testing.assert_array_equal(got, expect)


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


def test_submission_v1_and_v2_unpickle_as_navsim_classes(tmp_path):
  team = {k: "x" for k in submission.TEAM_FIELDS}
  poses = toy_scene.constant_velocity_poses(5.0)
  p1 = tmp_path / "v1.pkl"
  submission.write_submission(p1, team=team, predictions={"tok": poses})
  p2 = tmp_path / "v2.pkl"
  submission.write_submission(
    p2, team=team, first_stage_predictions={"a": poses}, second_stage_predictions={"b" * 17: poses}
  )
  got = submission.read_submission_poses(p2)
  np.testing.assert_allclose(got["second_stage_predictions"][0]["b" * 17], poses, rtol=1e-6)
  with open(p1, "rb") as f:
    raw = f.read()
  assert b"navsim.common.dataclasses" in raw and b"TrajectorySampling" in raw
  with submission._trajectory_classes():
    sub = pickle.loads(raw)
  traj = sub["predictions"][0]["tok"]
  assert type(traj).__module__ == "navsim.common.dataclasses"
  assert traj.trajectory_sampling.num_poses == 8 and traj.poses.dtype == np.float32


def test_polyline_project_matches_shapely():
  # Winding polylines, one with a segment 30x longer than the rest (the KD-tree bound fails for
  # points near it and they fall back to all segments), points near and far.
  import shapely

  rng = np.random.default_rng(0)
  for trial in range(12):
    n = int(rng.integers(20, 300))
    heading = np.cumsum(rng.normal(0, 0.3, n))
    step = rng.uniform(0.1, 3.0, n)
    if trial % 2:
      step[n // 2] *= 30
    line = np.cumsum(np.stack([np.cos(heading) * step, np.sin(heading) * step], -1), 0)
    pts = line[rng.integers(0, n, 300)] + rng.normal(0, [0.5, 5.0, 40.0][trial % 3], (300, 2))
    along, dist = geometry.polyline_project(line, pts)
    ls = shapely.LineString(line)
    np.testing.assert_allclose(dist, shapely.distance(ls, shapely.points(pts)), atol=1e-9)
    np.testing.assert_allclose(along, shapely.line_locate_point(ls, shapely.points(pts)), atol=1e-6)
