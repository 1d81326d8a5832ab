"""LiDAR of the synthetic world: a small ray-cast merged point cloud and its `.pcd` encoding.

One virtual spinning LiDAR on the roof casts `NUM_RINGS` x `NUM_AZIMUTHS` rays (a few thousand
points per sweep) at the world: the ground (road surface at z = 0, off-road surfaces raised by a
curb of `CURB_HEIGHT_M`), the object boxes of the frame (nearest hit wins, so boxes occlude
what is behind them) and, as extra returns, the curb faces along the road edges near the ego.
Intensity follows the surface (lane markings and traffic cones are bright), range noise is a
function of the frame token, so the same frame always gives the same bytes.

Frame: OpenScene stores the merged cloud in the LiDAR frame; the synthetic logs write
`lidar2ego` as the identity, so points are in the ego (rear-axle) frame, x forward, y left,
z up from the ground. Fields are NAVSIM's `LidarIndex` order, x, y, z, intensity, ring,
lidar_id, written as the PCD fields `x y z intensity ring lidar_info` (the names nuPlan's
`PointCloud.to_pcd_bin2` selects), binary: float32 coordinates, uint8 intensity, ring and id.
"""

from __future__ import annotations

import zlib

import numpy as np

from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic.render import GRASS, WALKWAY
from drivefuture_jax.data.synthetic.traffic import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from drivefuture_jax.data.synthetic.world import World
from drivefuture_jax.geometry import principal_value

SENSOR_XYZ = (1.2, 0.0, 1.9)  # roof LiDAR in the ego frame
NUM_RINGS = 20
NUM_AZIMUTHS = 120
ELEVATIONS_DEG = np.linspace(-25.0, 3.0, NUM_RINGS)
MAX_RANGE_M = 80.0
CURB_HEIGHT_M = 0.15
CURB_RANGE_M = 30.0
CURB_STEP_M = 1.0
RANGE_NOISE_M = 0.02
PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
PCD_DTYPE = np.dtype(
  [
    ("x", "<f4"),
    ("y", "<f4"),
    ("z", "<f4"),
    ("intensity", "u1"),
    ("ring", "u1"),
    ("lidar_info", "u1"),
  ]
)
CURB_RING = float(NUM_RINGS)  # ring index of the extra curb returns

# Intensity of ground labels (GRASS, ROAD, WALKWAY, CARPARK, STRIPE, WHITE, YELLOW_LINE).
_GROUND_INTENSITY = np.array([22.0, 10.0, 30.0, 14.0, 85.0, 95.0, 80.0], dtype=np.float32)
_CLASS_INTENSITY = {
  "vehicle": 45.0,
  "pedestrian": 18.0,
  "bicycle": 35.0,
  "traffic_cone": 120.0,
  "barrier": 75.0,
  "czone_sign": 110.0,
  "generic_object": 28.0,
}


def _curb_samples(world: World) -> np.ndarray:
  """(K, 2) points every CURB_STEP_M along the outer road edges (boundary type 3)."""
  geoms, cols, _ = world.layers.layers["boundaries"]
  pts = [
    geo.resample(np.asarray(g.coords), CURB_STEP_M)
    for g, kind in zip(geoms, cols["boundary_type_fid"], strict=True)
    if kind == 3
  ]
  return np.concatenate(pts) if pts else np.zeros((0, 2))


class LidarScanner:
  """Ray-casts merged LiDAR sweeps in one world.

  Args:
    world: the road network (its road edges give the curb returns).
    labels: (H, W) uint8 top-down ground label raster (`render.build_raster`).
    raster: (xmin, ymax, res) of that raster.
  """

  def __init__(self, world: World, labels: np.ndarray, raster: tuple):
    self.world = world
    self.labels = labels
    self.xmin, self.ymax, self.res = raster
    self.curbs = _curb_samples(world)
    self._elev = np.deg2rad(ELEVATIONS_DEG)

  def _rays(self, phase: float) -> tuple[np.ndarray, np.ndarray]:
    az = phase + np.arange(NUM_AZIMUTHS) * (2.0 * np.pi / NUM_AZIMUTHS)
    el, az = np.meshgrid(self._elev, az, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    ring = np.broadcast_to(np.arange(NUM_RINGS)[:, None], el.shape)
    return d.reshape(-1, 3), ring.reshape(-1).astype(np.float32)

  def _label_at(self, ego_pose, xy: np.ndarray) -> np.ndarray:
    x, y, yaw = ego_pose
    c, s = np.cos(yaw), np.sin(yaw)
    gx = x + c * xy[:, 0] - s * xy[:, 1]
    gy = y + s * xy[:, 0] + c * xy[:, 1]
    h, w = self.labels.shape
    col = np.clip(((gx - self.xmin) / self.res).astype(np.int64), 0, w - 1)
    row = np.clip(((self.ymax - gy) / self.res).astype(np.int64), 0, h - 1)
    return self.labels[row, col]

  def scan(self, ego_pose, boxes: np.ndarray, names, token: str) -> np.ndarray:
    """One merged sweep at an ego pose.

    Args:
      ego_pose: (x, y, yaw) of the ego rear axle, global.
      boxes: (N, 7) object boxes x, y, z, l, w, h, yaw, global (the ego is not among them).
      names: (N,) class names of the boxes.
      token: frame token (seeds the azimuth phase and the range noise).

    Returns:
      (6, P) float32 points in the ego/LiDAR frame: x, y, z, intensity, ring, lidar_id.
    """
    rng = np.random.default_rng(zlib.crc32(token.encode()))
    origin = np.asarray(SENSOR_XYZ, dtype=np.float64)
    dirs, ring = self._rays(float(rng.uniform(0.0, 2.0 * np.pi / NUM_AZIMUTHS)))
    # Ground: road level first; where that lands off-road, the curb-raised surface instead.
    dz = np.minimum(dirs[:, 2], -1e-9)
    t = np.where(dirs[:, 2] < -1e-6, origin[2] / -dz, np.inf)
    label = self._label_at(ego_pose, origin[:2] + dirs[:, :2] * np.minimum(t, 1e4)[:, None])
    off_road = (label == GRASS) | (label == WALKWAY)
    t_curb = np.where(dirs[:, 2] < -1e-6, (origin[2] - CURB_HEIGHT_M) / -dz, np.inf)
    t = np.where(off_road, t_curb, t)
    intensity = _GROUND_INTENSITY[label]
    # Object boxes: nearest hit over ground and boxes, so boxes occlude what is behind them.
    t_obj, k_obj, kinds = self._box_hits(ego_pose, boxes, names, origin, dirs)
    closer = t_obj < t
    if closer.any():
      obj_intensity = np.array([_CLASS_INTENSITY.get(str(v), 28.0) for v in kinds], np.float32)
      t = np.where(closer, t_obj, t)
      intensity = np.where(closer, obj_intensity[k_obj], intensity)
    keep = t <= MAX_RANGE_M
    t = t[keep] + rng.normal(0.0, RANGE_NOISE_M, int(keep.sum()))
    pts = origin + dirs[keep] * t[:, None]
    ray_points = np.stack(
      [
        pts[:, 0],
        pts[:, 1],
        pts[:, 2],
        np.clip(intensity[keep] + rng.normal(0.0, 3.0, len(t)), 0.0, 255.0),
        ring[keep],
        np.zeros(len(t)),
      ]
    )
    curb = self._curb_points(ego_pose, rng)
    points = np.concatenate([ray_points, curb], axis=1)
    # The ego's own footprint gives no returns (a merged cloud has them removed).
    inside = (np.abs(points[0] - EGO_REAR_AXLE_TO_CENTER) < EGO_LENGTH / 2.0 + 0.2) & (
      np.abs(points[1]) < EGO_WIDTH / 2.0 + 0.2
    )
    return points[:, ~inside].astype(np.float32)

  def _box_hits(self, ego_pose, boxes, names, origin: np.ndarray, dirs: np.ndarray):
    """First hit of every ray on the object boxes.

    Only the (box, ray) pairs whose azimuth falls inside the box's angular extent seen from
    the sensor get the slab test (in the box's frame).

    Returns:
      (R,) distance along each ray (inf: no hit), (R,) index of the box hit, (B,) box names.
    """
    n = len(dirs)
    t_obj = np.full(n, np.inf)
    k_obj = np.zeros(n, dtype=np.int64)
    x, y, yaw = ego_pose
    rel = np.asarray(boxes, np.float64).reshape(-1, 7)
    if not len(rel):
      return t_obj, k_obj, np.zeros(0, dtype=str)
    local = rel.copy()
    local[:, :2] = (rel[:, :2] - (x, y)) @ geo.rotz(-yaw)[:2, :2].T
    local[:, 6] = rel[:, 6] - yaw
    dxy = local[:, :2] - origin[:2]
    dist = np.hypot(dxy[:, 0], dxy[:, 1])
    radius = 0.5 * np.hypot(local[:, 3], local[:, 4]) + 0.05
    near = dist < MAX_RANGE_M + radius
    local, dxy, dist, radius = local[near], dxy[near], dist[near], radius[near]
    kinds = np.asarray(names)[near]
    if not len(local):
      return t_obj, k_obj, kinds
    half_angle = np.where(dist > radius, np.arcsin(np.minimum(1.0, radius / dist)), np.pi)
    box_az = np.arctan2(dxy[:, 1], dxy[:, 0])
    ray_az = np.arctan2(dirs[:NUM_AZIMUTHS, 1], dirs[:NUM_AZIMUTHS, 0])  # ring 0's columns
    seen = np.abs(principal_value(ray_az[None, :] - box_az[:, None])) <= half_angle[:, None]
    b, a = np.nonzero(seen)
    if not len(b):
      return t_obj, k_obj, kinds
    b = np.repeat(b, NUM_RINGS)
    ray = np.repeat(a, NUM_RINGS).reshape(-1, NUM_RINGS) + NUM_AZIMUTHS * np.arange(NUM_RINGS)
    ray = ray.reshape(-1)
    c, s = np.cos(local[b, 6]), np.sin(local[b, 6])
    o = origin[None, :] - local[b, :3]
    d = dirs[ray]
    o_box = np.stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2]], -1)
    d_box = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    d_box = np.where(np.abs(d_box) < 1e-12, 1e-12, d_box)
    half = local[b, 3:6] / 2.0
    t1 = (-half - o_box) / d_box
    t2 = (half - o_box) / d_box
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    hit = (t_far >= t_near) & (t_near > 0.0)
    b, ray, t_near = b[hit], ray[hit], t_near[hit]
    order = np.lexsort((t_near, ray))  # per ray, nearest first
    b, ray, t_near = b[order], ray[order], t_near[order]
    first = np.ones(len(ray), dtype=bool)
    first[1:] = ray[1:] != ray[:-1]
    t_obj[ray[first]] = t_near[first]
    k_obj[ray[first]] = b[first]
    return t_obj, k_obj, kinds

  def _curb_points(self, ego_pose, rng: np.random.Generator) -> np.ndarray:
    """(6, K) returns from the curb faces along road edges within CURB_RANGE_M."""
    x, y, yaw = ego_pose
    d = self.curbs - (x, y)
    close = np.einsum("ij,ij->i", d, d) < CURB_RANGE_M**2
    local = d[close] @ geo.rotz(-yaw)[:2, :2].T
    k = len(local)
    heights = np.array([0.04, 0.1])
    xy = np.repeat(local, len(heights), axis=0) + rng.normal(0.0, RANGE_NOISE_M, (k * 2, 2))
    z = np.tile(heights, k)
    return np.stack(
      [
        xy[:, 0],
        xy[:, 1],
        z,
        np.clip(40.0 + rng.normal(0.0, 3.0, 2 * k), 0.0, 255.0),
        np.full(2 * k, CURB_RING),
        np.zeros(2 * k),
      ]
    )


def encode_pcd(points: np.ndarray) -> bytes:
  """A binary PCD v0.7 file of a merged point cloud, as nuPlan's `PointCloud.parse` reads it.

  Args:
    points: (6, N) x, y, z, intensity, ring, lidar_id.

  Returns:
    The file bytes: a comment line, the 10 header lines nuPlan's `PointCloudHeader` has
    (VERSION, FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, VIEWPOINT, POINTS, DATA binary), then N
    little-endian rows of PCD_DTYPE: float32 x, y, z and uint8 intensity (rounded, 0..255),
    ring and lidar_id (nuPlan's `to_pcd_bin2` returns them all as float32).
  """
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[0] != len(PCD_FIELDS):
    raise ValueError(f"encode_pcd wants (6, N) points, got shape {points.shape}")
  num = points.shape[1]
  rows = np.zeros(num, dtype=PCD_DTYPE)
  for k, name in enumerate(PCD_FIELDS):
    v = points[k]
    if PCD_DTYPE[name].kind == "u":
      v = np.clip(np.round(v), 0, 255)
    rows[name] = v
  types = {"f": "F", "u": "U", "i": "I"}
  header = (
    "# .PCD v0.7 - Point Cloud Data file format\n"
    "VERSION 0.7\n"
    f"FIELDS {' '.join(PCD_FIELDS)}\n"
    f"SIZE {' '.join(str(PCD_DTYPE[f].itemsize) for f in PCD_FIELDS)}\n"
    f"TYPE {' '.join(types[PCD_DTYPE[f].kind] for f in PCD_FIELDS)}\n"
    f"COUNT {' '.join(['1'] * len(PCD_FIELDS))}\n"
    f"WIDTH {num}\n"
    "HEIGHT 1\n"
    "VIEWPOINT 0 0 0 1 0 0 0\n"
    f"POINTS {num}\n"
    "DATA binary\n"
  )
  return header.encode("ascii") + rows.tobytes()
