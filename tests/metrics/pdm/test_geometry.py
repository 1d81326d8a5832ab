"""Polygon rasters, box intersection and polyline projection against shapely."""

import numpy as np
from shapely.geometry import Point, Polygon

from drivefuture_jax.geometry import box_corners
from drivefuture_jax.metrics.pdm import cache_builder, geometry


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
