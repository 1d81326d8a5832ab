"""Polyline and pose helpers shared by the synthetic world, its traffic and its cameras.

Angle wrapping and SE(2) frame changes are the package's (`drivefuture_jax.geometry`).

Polylines are (M, 2) float64 arrays in the map's projected metric frame; arc length is the
cumulative segment length from the first point.
"""

from __future__ import annotations

import numpy as np
import shapely

from drivefuture_jax.geometry import box_corners, principal_value


def arc_length(points: np.ndarray) -> np.ndarray:
  """Cumulative arc length of a polyline.

  Args:
    points: (M, 2) polyline.

  Returns:
    (M,) arc length at each vertex, starting at 0.
  """
  seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
  return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, step: float) -> np.ndarray:
  """Resamples a polyline at (about) constant spacing, keeping both end points.

  Args:
    points: (M, 2) polyline.
    step: wanted spacing in metres.

  Returns:
    (K, 2) polyline with K >= 2.
  """
  cum = arc_length(points)
  n = max(2, int(np.ceil(cum[-1] / step)) + 1)
  s = np.linspace(0.0, cum[-1], n)
  return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def vertex_normals(points: np.ndarray) -> np.ndarray:
  """Unit left normals at the vertices of a polyline (averaged over adjacent segments).

  Args:
    points: (M, 2) polyline, M >= 2.

  Returns:
    (M, 2) unit vectors pointing to the left of the direction of travel.
  """
  d = np.diff(points, axis=0)
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  t = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]], axis=0)
  t /= np.linalg.norm(t, axis=1, keepdims=True)
  return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
  """Offsets a polyline sideways (positive = left of travel).

  Args:
    points: (M, 2) polyline.
    distance: lateral offset in metres.

  Returns:
    (M, 2) offset polyline.
  """
  return points + distance * vertex_normals(points)


def headings(points: np.ndarray) -> np.ndarray:
  """Heading of each vertex (direction of the following segment; the last copies the previous).

  Args:
    points: (M, 2) polyline.

  Returns:
    (M,) radians.
  """
  d = np.diff(points, axis=0)
  h = np.arctan2(d[:, 1], d[:, 0])
  return np.concatenate([h, h[-1:]])


def pose_at(points: np.ndarray, cum: np.ndarray, s: float) -> tuple[float, float, float]:
  """Position and heading at arc length `s` along a polyline (clamped to its ends).

  Args:
    points: (M, 2) polyline.
    cum: (M,) its arc length.
    s: arc length in metres.

  Returns:
    (x, y, yaw).
  """
  s = min(max(s, 0.0), cum[-1])
  i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2))
  seg = points[i + 1] - points[i]
  length = cum[i + 1] - cum[i]
  f = 0.0 if length <= 0 else (s - cum[i]) / length
  p = points[i] + f * seg
  return float(p[0]), float(p[1]), float(np.arctan2(seg[1], seg[0]))


def curvature_at(points: np.ndarray, cum: np.ndarray, s: float, ds: float = 2.0) -> float:
  """Signed curvature (1/m, positive = turning left) at arc length `s`.

  Args:
    points: (M, 2) polyline.
    cum: (M,) its arc length.
    s: arc length in metres.
    ds: half window for the finite difference.

  Returns:
    Curvature in 1/m.
  """
  lo, hi = max(s - ds, 0.0), min(s + ds, cum[-1])
  if hi - lo < 1e-3:
    return 0.0
  turn = principal_value(pose_at(points, cum, hi)[2] - pose_at(points, cum, lo)[2])
  return float(turn / (hi - lo))


def bezier(p0, h0, p3, h3, step: float = 1.0) -> np.ndarray:
  """Cubic Bezier from pose (p0, h0) to pose (p3, h3), sampled about every `step` metres.

  Args:
    p0: (2,) start point.
    h0: start heading (radians).
    p3: (2,) end point.
    h3: end heading (radians).
    step: sample spacing.

  Returns:
    (K, 2) polyline.
  """
  p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
  d = 0.4 * np.linalg.norm(p3 - p0)
  p1 = p0 + d * np.array([np.cos(h0), np.sin(h0)])
  p2 = p3 - d * np.array([np.cos(h3), np.sin(h3)])
  n = max(4, int(np.ceil(1.3 * np.linalg.norm(p3 - p0) / step)) + 1)
  t = np.linspace(0.0, 1.0, n)[:, None]
  pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
  return resample(pts, step)


def yaw_to_quaternion(yaw: float) -> np.ndarray:
  """Quaternion (w, x, y, z) of a rotation by `yaw` about +z.

  Args:
    yaw: radians.

  Returns:
    (4,) float64.
  """
  return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


def rotz(yaw: float) -> np.ndarray:
  """3x3 rotation about +z.

  Args:
    yaw: radians.

  Returns:
    (3, 3) float64.
  """
  c, s = np.cos(yaw), np.sin(yaw)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_polygons(x, y, yaw, length, width) -> np.ndarray:
  """Shapely footprints of boxes centred at (x, y): (...) arrays -> (...) polygons.

  Corners by `drivefuture_jax.geometry.box_corners` (front left first).
  """
  return shapely.polygons(box_corners(x, y, yaw, length, width))
