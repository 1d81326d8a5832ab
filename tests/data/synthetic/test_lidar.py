"""Tests of the synthetic world's LiDAR: the PCD layout nuPlan parses, geometry of the sweep."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from drivefuture_jax.data import sensors
from drivefuture_jax.data.synthetic import lidar, traffic
from drivefuture_jax.data.synthetic.render import build_raster
from drivefuture_jax.data.synthetic.world import LOCATIONS, build_world

# The header keys nuPlan's PointCloudHeader has, in the order its `save` writes them.
NUPLAN_HEADER_KEYS = (
  "version",
  "fields",
  "size",
  "type",
  "count",
  "width",
  "height",
  "viewpoint",
  "points",
  "data",
)


@pytest.fixture(scope="module")
def scanner_and_ego():
  world = build_world(LOCATIONS[0], 3)
  labels, raster = build_raster(world)
  trace = traffic.simulate(world, np.random.default_rng(0), traffic.NORMAL, 2, 0.0)
  return lidar.LidarScanner(world, labels, raster), trace.frames[0]


def _global_box(ego, forward: float, left: float, length=4.5, width=2.0, height=1.6):
  x, y, yaw = ego
  c, s = np.cos(yaw), np.sin(yaw)
  return np.array(
    [
      [
        x + c * forward - s * left,
        y + s * forward + c * left,
        height / 2,
        length,
        width,
        height,
        yaw,
      ]
    ]
  )


def _file_intensity(data: bytes, offset: int) -> np.ndarray:
  return np.frombuffer(data[offset:], dtype=lidar.PCD_DTYPE)["intensity"]


def test_pcd_header_is_what_nuplan_parses_and_round_trips(tmp_path):
  rng = np.random.default_rng(0)
  points = rng.normal(size=(6, 37)).astype(np.float32)
  points[3:] = rng.integers(0, 256, size=(3, 37))  # intensity, ring, lidar_id: uint8 in the file
  data = lidar.encode_pcd(points)
  lines, offset = [], 0
  while True:
    end = data.index(b"\n", offset)
    line = data[offset:end].decode("utf8").strip()
    offset = end + 1
    if line.startswith("#"):
      continue
    lines.append(line.split())
    if line.split()[0].lower() == "data":
      break
  header = {cols[0].lower(): cols[1:] for cols in lines}
  # nuPlan builds its header from exactly these keys (an extra or missing one is a TypeError).
  assert tuple(header) == NUPLAN_HEADER_KEYS
  assert header["fields"] == ["x", "y", "z", "intensity", "ring", "lidar_info"]
  assert all(int(v) == 1 for v in header["count"]) and header["data"] == ["binary"]
  assert [int(v) for v in header["viewpoint"]] == [0, 0, 0, 1, 0, 0, 0]  # ints, as nuPlan casts
  assert int(header["points"][0]) == int(header["width"][0]) == 37
  assert header["type"] == ["F", "F", "F", "U", "U", "U"]
  assert header["size"] == ["4", "4", "4", "1", "1", "1"]
  # Rows as nuPlan reads them: one numpy record per point, types from TYPE and SIZE.
  kinds = {"F": "<f", "U": "<u"}
  columns = zip(header["fields"], header["type"], header["size"], strict=True)
  dtype = np.dtype([(f, kinds[t] + size) for f, t, size in columns])
  assert len(data) - offset == 37 * dtype.itemsize == 37 * 15
  table = np.frombuffer(data[offset:], dtype=dtype)
  decoded = np.stack([table[f].astype(np.float32) for f in dtype.names])
  np.testing.assert_array_equal(decoded, points)
  path = tmp_path / "x.pcd"
  path.write_bytes(data)
  np.testing.assert_array_equal(sensors.load_lidar_pcd(path), points)
  # Intensity is rounded and clipped to a byte.
  points[3, 0] = 300.4
  assert _file_intensity(lidar.encode_pcd(points), offset)[0] == 255
  with pytest.raises(ValueError, match=r"\(6, N\)"):
    lidar.encode_pcd(points[:4])


def test_sweep_is_small_deterministic_and_in_the_ego_frame(scanner_and_ego):
  scanner, state = scanner_and_ego
  a = scanner.scan(state.ego, state.boxes, state.names, "00112233445566aa")
  b = scanner.scan(state.ego, state.boxes, state.names, "00112233445566aa")
  c = scanner.scan(state.ego, state.boxes, state.names, "00112233445566ab")
  assert a.dtype == np.float32 and a.shape[0] == 6 and 1000 < a.shape[1] < 5000
  np.testing.assert_array_equal(a, b)
  assert a.shape != c.shape or not np.array_equal(a, c)
  assert np.all(np.hypot(a[0], a[1]) <= lidar.MAX_RANGE_M + 1.0)
  assert np.all((a[3] >= 0) & (a[3] <= 255)) and np.all(a[5] == 0)
  # No returns from the ego's own footprint.
  inside = (np.abs(a[0] - traffic.EGO_REAR_AXLE_TO_CENTER) < traffic.EGO_LENGTH / 2) & (
    np.abs(a[1]) < traffic.EGO_WIDTH / 2
  )
  assert not inside.any()
  # Without objects, every ray return is ground: the road (z = 0) or the curb-raised off-road
  # surface.
  bare = scanner.scan(state.ego, np.zeros((0, 7)), np.array([], dtype=str), "00112233445566aa")
  ground = bare[:, bare[4] < lidar.NUM_RINGS]
  near_level = np.minimum(np.abs(ground[2]), np.abs(ground[2] - lidar.CURB_HEIGHT_M))
  assert ground.shape[1] > 1000 and np.all(near_level < 0.1)
  assert np.sum(np.abs(ground[2]) < 0.06) > 100  # the road the ego drives on


def test_boxes_are_hit_and_occlude_the_ground(scanner_and_ego):
  scanner, state = scanner_and_ego
  empty = np.zeros((0, 7))
  bare = scanner.scan(state.ego, empty, np.array([], dtype=str), "0123456789abcdef")
  box = _global_box(state.ego, forward=12.0, left=0.0)
  hit = scanner.scan(state.ego, box, np.array(["vehicle"]), "0123456789abcdef")
  # Returns on the box's rear face (x = 12 - 2.25 in the ego frame), within its height.
  on_face = (np.abs(hit[0] - 9.75) < 0.1) & (np.abs(hit[1]) < 1.0) & (hit[2] < 1.6)
  assert on_face.sum() >= 5
  assert np.all(hit[3, on_face] > 30.0)  # vehicle intensity, not the road's

  # Its shadow: ground right behind the box (seen from the roof) has no returns any more.
  def shadow(p):
    return np.sum((p[0] > 14.5) & (p[0] < 20.0) & (np.abs(p[1]) < 0.6) & (p[2] < 0.3))

  assert shadow(bare) > 0 and shadow(hit) == 0


def test_curb_returns_follow_the_road_edges(scanner_and_ego):
  scanner, state = scanner_and_ego
  points = scanner.scan(state.ego, state.boxes, state.names, "fedcba9876543210")
  curb = points[:, points[4] == lidar.CURB_RING]
  assert curb.shape[1] > 10
  assert np.all(np.hypot(curb[0], curb[1]) < lidar.CURB_RANGE_M + 0.5)
  assert np.all((curb[2] > 0.0) & (curb[2] < lidar.CURB_HEIGHT_M))


def test_every_log_frame_has_its_point_cloud(world_root):
  osr = world_root / "openscene"
  for split in ("synthetic_train", "synthetic_test", "synthetic_hard"):
    for log in (osr / "navsim_logs" / split).glob("*.pkl"):
      frames = pickle.loads(log.read_bytes())
      for k, f in enumerate(frames):
        assert f["lidar_path"] == f"{f['log_name']}/MergedPointCloud/{f['token']}.pcd"
        np.testing.assert_array_equal(f["lidar2ego"], np.eye(4))
        if k % 7:
          continue
        points = sensors.load_lidar_pcd(osr / "sensor_blobs" / split / f["lidar_path"])
        assert points.shape[0] == 6 and 1000 < points.shape[1] < 5000, points.shape
        assert np.all(np.hypot(points[0], points[1]) < 85.0)
