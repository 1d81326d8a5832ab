"""Planar geometry of the whole package: angle wrapping, SE(2) frame changes, box corners.

The lowest layer: numpy only, so `data/`, `metrics/` and `viz/` share one copy. Poses are
(..., 3) arrays of (x, y, heading) in radians, points and vectors (..., 2) arrays of (x, y); an
origin is the (..., 3) pose of a local frame in the global one, broadcastable against the poses
or points it converts (one origin for all of them, or one per leading index).

The PDM scorer reproduces NAVSIM's scores bit for bit, and they sit on floating-point cliffs
(strict thresholds, an unclipped arccos for an agent straight ahead). Every formula here
therefore keeps the order of floating-point operations the scorer was matched to NAVSIM with; do
not "simplify" one (factor the rotation out of the translation, reorder a sum, ...) without
running the NAVSIM fixture tests (tests/metrics/pdm/test_navsim_fixtures.py).

Two angle ranges exist because nuPlan uses both, in different places of the same pipeline:
`principal_value` ([-pi, pi), a modulo) and `normalize_angle` ([-pi, pi], arctan2 of sin and cos).
They agree to rounding inside the range but differ in the last bits and at +-pi, so each caller
keeps the one its reference uses.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------
# Angles


def principal_value(angle):
  """Wraps angles to [-pi, pi) as nuPlan's `principal_value`: (a + pi) mod 2 pi - pi.

  Operators only, so numpy arrays, Python floats and jax arrays (inside jit too) all work, and
  nuPlan's rounding is kept: pi maps to -pi.

  Args:
    angle: (...) radians.

  Returns:
    (...) radians in [-pi, pi), same type as `angle`.
  """
  return (angle + np.pi) % (2.0 * np.pi) - np.pi


def normalize_angle(angle, xp=np) -> np.ndarray:
  """Wraps angles to [-pi, pi] as NAVSIM's `normalize_angle`: arctan2(sin a, cos a).

  Both ends occur: pi stays pi and -pi stays -pi (the sign of sin(a) picks the end).

  Args:
    angle: (...) radians.
    xp: the array namespace, numpy or (inside jit) jax.numpy.

  Returns:
    (...) radians in [-pi, pi].
  """
  return xp.arctan2(xp.sin(angle), xp.cos(angle))


# ---------------------------------------------------------------------------------------------
# SE(2) frames


def rotate(vectors, heading) -> np.ndarray:
  """Rotates vectors counter-clockwise by `heading` (a local velocity -> a global one).

  Args:
    vectors: (..., 2) vectors.
    heading: (...) radians, broadcastable against vectors[..., 0].

  Returns:
    (..., 2) rotated vectors.
  """
  v = np.asarray(vectors, dtype=np.float64)
  c, s = np.cos(heading), np.sin(heading)
  return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def along_heading(poses, distance) -> np.ndarray:
  """Points `distance` ahead of poses along their heading (e.g. a rear axle -> its box centre).

  Args:
    poses: (..., 3) (x, y, heading).
    distance: (...) metres, broadcastable against poses[..., 0].

  Returns:
    (..., 2) float64 (x, y).
  """
  p = np.asarray(poses, dtype=np.float64)
  h = p[..., 2]
  return np.stack([p[..., 0] + distance * np.cos(h), p[..., 1] + distance * np.sin(h)], axis=-1)


def _to_global_xy(p: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  c, s = np.cos(o[..., 2]), np.sin(o[..., 2])
  # Left to right, (origin + c x) - s y: origin + (c x - s y) rounds differently, and the
  # NAVSIM fixture tests pin this order.
  return o[..., 0] + c * p[..., 0] - s * p[..., 1], o[..., 1] + s * p[..., 0] + c * p[..., 1]


def _to_local_xy(p: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  c, s = np.cos(o[..., 2]), np.sin(o[..., 2])
  dx, dy = p[..., 0] - o[..., 0], p[..., 1] - o[..., 1]
  return c * dx + s * dy, -s * dx + c * dy


def local_to_global_points(points, origin) -> np.ndarray:
  """Points of the frame `origin` -> global points.

  Args:
    points: (..., 2) local (x, y).
    origin: (..., 3) global pose of the local frame, broadcastable against points[..., 0].

  Returns:
    (..., 2) float64 global (x, y).
  """
  p, o = np.asarray(points, np.float64), np.asarray(origin, np.float64)
  return np.stack(_to_global_xy(p, o), axis=-1)


def global_to_local_points(points, origin) -> np.ndarray:
  """Global points -> points of the frame `origin`; inverse of `local_to_global_points`.

  Args:
    points: (..., 2) global (x, y).
    origin: (..., 3) global pose of the local frame, broadcastable against points[..., 0].

  Returns:
    (..., 2) float64 local (x, y).
  """
  p, o = np.asarray(points, np.float64), np.asarray(origin, np.float64)
  return np.stack(_to_local_xy(p, o), axis=-1)


def local_to_global(poses, origin) -> np.ndarray:
  """Poses of the frame `origin` -> global poses (what nuPlan's `relative_to_absolute_poses` does).

  Args:
    poses: (..., 3) local (x, y, heading).
    origin: (..., 3) global pose of the local frame, broadcastable against poses.

  Returns:
    (..., 3) float64 global poses, heading wrapped by `normalize_angle` (as NAVSIM does).
  """
  p, o = np.asarray(poses, np.float64), np.asarray(origin, np.float64)
  return np.stack([*_to_global_xy(p, o), normalize_angle(o[..., 2] + p[..., 2])], axis=-1)


def global_to_local(poses, origin) -> np.ndarray:
  """Global poses -> poses of the frame `origin` (nuPlan's `absolute_to_relative_poses`).

  Inverse of `local_to_global` up to rounding.

  Args:
    poses: (..., 3) global (x, y, heading).
    origin: (..., 3) global pose of the local frame, broadcastable against poses.

  Returns:
    (..., 3) float64 local poses, heading wrapped by `normalize_angle` (as NAVSIM does).
  """
  p, o = np.asarray(poses, np.float64), np.asarray(origin, np.float64)
  return np.stack([*_to_local_xy(p, o), normalize_angle(p[..., 2] - o[..., 2])], axis=-1)


def with_vertex_headings(line) -> np.ndarray:
  """(M, 2) polyline -> (M, 3) poses heading to the next vertex (the last repeats its own).

  nuPlan's discrete baseline paths; a single vertex heads along 0.
  """
  line = np.asarray(line, dtype=np.float64)
  d = np.diff(line, axis=0)
  h = np.arctan2(d[:, 1], d[:, 0])
  h = np.concatenate([h, h[-1:]]) if len(h) else np.zeros(len(line))
  return np.concatenate([line, h[:, None]], axis=1)


# ---------------------------------------------------------------------------------------------
# Oriented boxes

BOX_CORNER_NAMES = ("front_left", "rear_left", "rear_right", "front_right")
"""Order of `box_corners`: nuPlan's `OrientedBox.all_corners` and NAVSIM's `BBCoordsIndex`."""


def box_corners(x, y, heading, length, width) -> np.ndarray:
  """Corners of oriented boxes centred at (x, y), in `BOX_CORNER_NAMES` order.

  The corner is centre + lon (cos h, sin h) + lat (-sin h, cos h): the formula the PDM scorer's
  collision, drivable-area and TTC checks were matched to NAVSIM with. nuPlan's own polygons
  differ in the last bits (`nuplan_box_corners`).

  Args:
    x, y, heading, length, width: broadcastable arrays (...) (length along the heading).

  Returns:
    (..., 4, 2) corners.
  """
  x, y, heading, length, width = np.broadcast_arrays(x, y, heading, length, width)
  c, s = np.cos(heading), np.sin(heading)
  hl, hw = length / 2.0, width / 2.0
  lon = np.stack([hl, -hl, -hl, hl], axis=-1)
  lat = np.stack([hw, hw, -hw, -hw], axis=-1)
  cx = x[..., None] + lon * c[..., None] - lat * s[..., None]
  cy = y[..., None] + lon * s[..., None] + lat * c[..., None]
  return np.stack([cx, cy], axis=-1)


def nuplan_box_corners(x, y, heading, length, width) -> np.ndarray:
  """Corners as nuPlan's `OrientedBox` computes them, bit for bit (`BOX_CORNER_NAMES` order).

  nuPlan moves the centre by lat * (cos, sin)(h + pi/2) + lon * (cos, sin)(h); cos(h + pi/2) is
  not exactly -sin(h), so these corners (and the GEOS centroid of their polygon) differ from
  `box_corners` in the last bits. That decides nuPlan's NaN relative angle of an agent straight
  ahead, so `metrics.pdm.geometry.box_centroids` builds its polygons from these.

  Args:
    x, y, heading, length, width: broadcastable arrays (...).

  Returns:
    (..., 4, 2) float64 corners.
  """
  args = (np.asarray(a, np.float64) for a in (x, y, heading, length, width))
  x, y, h, length, width = np.broadcast_arrays(*args)
  lon = np.stack([length, -length, -length, length], -1) / 2.0
  lat = np.stack([width, width, -width, -width], -1) / 2.0
  hh = h[..., None]
  cx = x[..., None] + ((lat * np.cos(hh + np.pi / 2.0)) + (lon * np.cos(hh)))
  cy = y[..., None] + ((lat * np.sin(hh + np.pi / 2.0)) + (lon * np.sin(hh)))
  return np.stack([cx, cy], axis=-1)
