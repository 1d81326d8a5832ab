"""Angle wrapping, SE(2) frame changes and box corners of `drivefuture_jax.geometry`.

Checked against independent plain formulas (floor-based wrapping, homogeneous matrices, a
rectangle worked out by hand), batched against per-element calls, and bit for bit against the
written-out operation order that the PDM scorer's NAVSIM fixtures depend on.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivefuture_jax import geometry

TWO_PI = 2.0 * np.pi


def _pose_matrix(pose):
  c, s = np.cos(pose[2]), np.sin(pose[2])
  return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0.0, 0.0, 1.0]])


def _random_poses(rng, shape, spread=50.0):
  xy = rng.normal(size=shape + (2,)) * spread
  return np.concatenate([xy, rng.uniform(-3 * np.pi, 3 * np.pi, shape + (1,))], axis=-1)


# --- angles -------------------------------------------------------------------------------------


def test_principal_value_range_edges():
  pv = geometry.principal_value
  # pi belongs to the other end: [-pi, pi).
  for a in (np.pi, -np.pi, 3 * np.pi, -3 * np.pi):
    assert pv(a) == -np.pi
  assert pv(0.0) == 0.0
  assert pv(TWO_PI) == 0.0
  assert pv(np.nextafter(np.pi, 0.0)) < np.pi
  a = np.random.default_rng(0).uniform(-100.0, 100.0, 10_000)
  w = pv(a)
  assert np.all((w >= -np.pi) & (w < np.pi))


def test_principal_value_agrees_with_a_floor_formula():
  a = np.random.default_rng(1).uniform(-100.0, 100.0, 10_000)
  plain = a - TWO_PI * np.floor((a + np.pi) / TWO_PI)
  np.testing.assert_allclose(geometry.principal_value(a), plain, rtol=0, atol=1e-12)
  # The same value modulo 2 pi: the wrapped angle points the same way.
  np.testing.assert_allclose(np.cos(geometry.principal_value(a)), np.cos(a), atol=1e-12)
  np.testing.assert_allclose(np.sin(geometry.principal_value(a)), np.sin(a), atol=1e-12)


def test_principal_value_scalars_and_jit():
  assert isinstance(geometry.principal_value(7.0), float)
  assert geometry.principal_value(7.0) == pytest.approx(7.0 - TWO_PI, abs=1e-15)
  a = np.random.default_rng(2).uniform(-20.0, 20.0, 100)
  with jax.enable_x64(True):
    got = jax.jit(geometry.principal_value)(jnp.asarray(a))
  # Operators only, so the jitted program is the numpy formula, bit for bit.
  np.testing.assert_array_equal(np.asarray(got), geometry.principal_value(a))


def test_normalize_angle_keeps_both_ends_and_agrees_inside():
  na = geometry.normalize_angle
  assert na(np.pi) == np.pi
  assert na(-np.pi) == -np.pi
  a = np.random.default_rng(3).uniform(-100.0, 100.0, 10_000)
  w = na(a)
  assert np.all((w >= -np.pi) & (w <= np.pi))
  inside = np.abs(geometry.principal_value(a)) < np.pi - 1e-9
  np.testing.assert_allclose(w[inside], geometry.principal_value(a)[inside], rtol=0, atol=1e-12)


# --- frames -------------------------------------------------------------------------------------


def test_global_to_local_matches_homogeneous_matrices():
  rng = np.random.default_rng(4)
  origin = np.array([3.0, -2.0, 2.8])
  poses = _random_poses(rng, (6,), spread=20.0)
  local = geometry.global_to_local(poses, origin)
  inv = np.linalg.inv(_pose_matrix(origin))
  for pose, got in zip(poses, local, strict=True):
    m = inv @ _pose_matrix(pose)
    np.testing.assert_allclose(got, [m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])], atol=1e-9)
  np.testing.assert_allclose(
    geometry.local_to_global_points(poses[:, :2], origin),
    (_pose_matrix(origin) @ np.c_[poses[:, :2], np.ones(6)].T).T[:, :2],
    atol=1e-9,
  )


def test_local_global_round_trip():
  rng = np.random.default_rng(5)
  origin = _random_poses(rng, ())
  poses = _random_poses(rng, (50,))
  back = geometry.global_to_local(geometry.local_to_global(poses, origin), origin)
  np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)
  np.testing.assert_allclose(back[:, 2], geometry.normalize_angle(poses[:, 2]), atol=1e-12)
  points = poses[:, :2]
  np.testing.assert_allclose(
    geometry.local_to_global_points(geometry.global_to_local_points(points, origin), origin),
    points,
    atol=1e-9,
  )
  # Headings come back wrapped to [-pi, pi].
  assert np.all(np.abs(geometry.local_to_global(poses, origin)[:, 2]) <= np.pi)


def test_frames_batched_equal_per_element():
  rng = np.random.default_rng(6)
  origins = _random_poses(rng, (4,))  # one frame per batch row
  poses = _random_poses(rng, (4, 7))
  for fn in (geometry.local_to_global, geometry.global_to_local):
    batched = fn(poses, origins[:, None])
    for i in range(4):
      np.testing.assert_array_equal(batched[i], fn(poses[i], origins[i]))
      for j in range(7):
        np.testing.assert_array_equal(batched[i, j], fn(poses[i, j], origins[i]))
  for fn in (geometry.local_to_global_points, geometry.global_to_local_points):
    batched = fn(poses[..., :2], origins[:, None])
    for i in range(4):
      np.testing.assert_array_equal(batched[i], fn(poses[i, :, :2], origins[i]))
  np.testing.assert_array_equal(
    geometry.local_to_global(poses, origins[:, None])[..., :2],
    geometry.local_to_global_points(poses[..., :2], origins[:, None]),
  )


def test_frames_keep_the_scorer_operation_order():
  # The PDM scorer matches NAVSIM bit for bit with exactly these sums; pin them.
  rng = np.random.default_rng(7)
  o = _random_poses(rng, (), spread=1e5)  # UTM-sized offsets, where rounding shows
  p = _random_poses(rng, (200,))
  c, s = np.cos(o[2]), np.sin(o[2])
  glob = geometry.local_to_global(p, o)
  np.testing.assert_array_equal(glob[:, 0], o[0] + c * p[:, 0] - s * p[:, 1])
  np.testing.assert_array_equal(glob[:, 1], o[1] + s * p[:, 0] + c * p[:, 1])
  np.testing.assert_array_equal(
    glob[:, 2], np.arctan2(np.sin(o[2] + p[:, 2]), np.cos(o[2] + p[:, 2]))
  )
  dx, dy = p[:, 0] - o[0], p[:, 1] - o[1]
  loc = geometry.global_to_local(p, o)
  np.testing.assert_array_equal(loc[:, 0], c * dx + s * dy)
  np.testing.assert_array_equal(loc[:, 1], -s * dx + c * dy)


def test_rotate_and_along_heading():
  rng = np.random.default_rng(8)
  v = rng.normal(size=(30, 2))
  h = rng.uniform(-np.pi, np.pi, 30)
  np.testing.assert_allclose(geometry.rotate(geometry.rotate(v, h), -h), v, atol=1e-12)
  np.testing.assert_allclose(geometry.rotate([1.0, 0.0], np.pi / 2), [0.0, 1.0], atol=1e-15)
  np.testing.assert_allclose(
    np.linalg.norm(geometry.rotate(v, h), axis=-1), np.linalg.norm(v, axis=-1)
  )
  poses = _random_poses(rng, (30,))
  d = rng.uniform(0, 5, 30)
  np.testing.assert_allclose(
    geometry.along_heading(poses, d),
    geometry.local_to_global_points(np.stack([d, np.zeros(30)], -1), poses),
    atol=1e-9,
  )


# --- boxes --------------------------------------------------------------------------------------


def test_box_corners_of_a_hand_computed_rectangle():
  # Centre (1, 2), 4 m long, 2 m wide, heading +y: the front is at y = 4, the left at x = 0.
  corners = geometry.box_corners(1.0, 2.0, np.pi / 2, 4.0, 2.0)
  np.testing.assert_allclose(corners, [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
  assert geometry.BOX_CORNER_NAMES == ("front_left", "rear_left", "rear_right", "front_right")
  # Heading 0 is exact: corners at the centre +- (length, width) / 2.
  np.testing.assert_array_equal(
    geometry.box_corners(1.0, 2.0, 0.0, 4.0, 2.0), [[3, 3], [-1, 3], [-1, 1], [3, 1]]
  )


def test_box_corners_batched_and_shape():
  rng = np.random.default_rng(9)
  boxes = rng.uniform([-9, -9, -4, 1, 1], [9, 9, 4, 6, 3], size=(3, 5, 5))
  corners = geometry.box_corners(*np.moveaxis(boxes, -1, 0))
  assert corners.shape == (3, 5, 4, 2)
  for idx in np.ndindex(3, 5):
    np.testing.assert_array_equal(corners[idx], geometry.box_corners(*boxes[idx]))
  # Counter-clockwise rectangles of area length * width.
  x, y = corners[..., 0], corners[..., 1]
  area = 0.5 * (x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)
  np.testing.assert_allclose(area, boxes[..., 3] * boxes[..., 4], rtol=1e-12)
  # Scalar length and width broadcast against arrays of boxes (the ego's size).
  ego = geometry.box_corners(boxes[..., 0], boxes[..., 1], boxes[..., 2], 5.176, 2.297)
  assert ego.shape == (3, 5, 4, 2)


def test_nuplan_box_corners_differ_only_in_the_last_bits():
  rng = np.random.default_rng(10)
  boxes = rng.uniform([-9e4, -9e4, -4, 1, 1], [9e4, 9e4, 4, 6, 3], size=(1000, 5))
  ours = geometry.box_corners(*boxes.T)
  nuplan = geometry.nuplan_box_corners(*boxes.T)
  np.testing.assert_allclose(nuplan, ours, rtol=0, atol=1e-9)
  # cos(h + pi/2) is not exactly -sin(h): the reason both formulas exist.
  assert not np.array_equal(nuplan, ours)
