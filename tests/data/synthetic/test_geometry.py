"""The synthetic world's polyline and pose helpers against hand-computed values."""

import numpy as np
import pytest
import shapely

from drivefuture_jax.data.synthetic import geometry as geo

# An L: 3 m east, then 4 m north.
ELL = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])


def test_arc_length_and_resample_keep_the_ends():
  np.testing.assert_allclose(geo.arc_length(ELL), [0.0, 3.0, 7.0])
  pts = geo.resample(ELL, 0.5)
  assert len(pts) == 15
  np.testing.assert_allclose(pts[[0, -1]], ELL[[0, -1]])
  np.testing.assert_allclose(np.diff(geo.arc_length(pts)), 0.5)  # equal spacing along the L
  assert len(geo.resample(ELL[:2], 10.0)) == 2


def test_normals_offsets_and_headings():
  normals = geo.vertex_normals(ELL)
  s = np.sqrt(0.5)
  np.testing.assert_allclose(normals, [[0.0, 1.0], [-s, s], [-1.0, 0.0]], atol=1e-12)
  np.testing.assert_allclose(geo.offset(ELL[:2], 2.0), [[0.0, 2.0], [3.0, 2.0]])
  np.testing.assert_allclose(geo.headings(ELL), [0.0, np.pi / 2, np.pi / 2])


def test_pose_and_curvature_along_a_polyline():
  cum = geo.arc_length(ELL)
  assert geo.pose_at(ELL, cum, 1.5) == pytest.approx((1.5, 0.0, 0.0))
  assert geo.pose_at(ELL, cum, 5.0) == pytest.approx((3.0, 2.0, np.pi / 2))
  assert geo.pose_at(ELL, cum, -1.0) == pytest.approx((0.0, 0.0, 0.0))  # clamped
  assert geo.pose_at(ELL, cum, 99.0) == pytest.approx((3.0, 4.0, np.pi / 2))
  # A circle of radius 10 turning left: curvature 1/10 (to the chords: a segment is 8 cm of 4 m).
  a = np.linspace(0.0, np.pi, 400)
  arc = np.stack([10 * np.sin(a), 10 - 10 * np.cos(a)], 1)
  assert geo.curvature_at(arc, geo.arc_length(arc), 15.0) == pytest.approx(0.1, rel=3e-2)
  mirrored = arc * [1.0, -1.0]  # the same circle turning right
  assert geo.curvature_at(mirrored, geo.arc_length(mirrored), 15.0) == pytest.approx(-0.1, rel=3e-2)
  assert geo.curvature_at(ELL, cum, 0.0, ds=0.0) == 0.0


def test_bezier_leaves_and_arrives_along_the_headings():
  pts = geo.bezier((0.0, 0.0), 0.0, (20.0, 20.0), np.pi / 2, step=0.5)
  np.testing.assert_allclose(pts[[0, -1]], [[0.0, 0.0], [20.0, 20.0]], atol=1e-9)
  h = geo.headings(pts)
  assert abs(h[0]) < 0.05 and abs(h[-2] - np.pi / 2) < 0.05
  assert np.diff(geo.arc_length(pts)).max() < 0.5 + 1e-9


def test_rotations_and_footprints():
  q = geo.yaw_to_quaternion(np.pi / 2)
  np.testing.assert_allclose(q, [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
  np.testing.assert_allclose(geo.rotz(np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
  boxes = geo.box_polygons(
    np.array([1.0, 10.0]), np.array([2.0, 0.0]), np.array([0.0, 0.5]), 4.0, 2.0
  )
  assert boxes.shape == (2,) and shapely.area(boxes) == pytest.approx([8.0, 8.0])
  np.testing.assert_allclose(shapely.bounds(boxes[0]), [-1.0, 1.0, 3.0, 3.0])
