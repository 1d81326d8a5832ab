"""Camera images and LiDAR point clouds: decoded lazily, both PCD encodings, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from drivefuture_jax.data import sensors
from drivefuture_jax.data.errors import SensorFileError
from drivefuture_jax.data.scenes import SceneFilter, SceneLoader

from .conftest import token_of


def test_images_decode_lazily_and_absent_ones_fail_clearly(paths):
  loader = SceneLoader(
    log_dir=paths.navsim_logs("mini"),
    scene_filter=SceneFilter(),
    sensor_root=paths.sensor_blobs("mini"),
  )
  agent_input = loader.get_agent_input(token_of(1, 3))
  image = agent_input.load_image(0, "CAM_F0")
  assert image.shape == (16, 32, 3) and image.dtype == np.uint8
  assert image[..., 0].mean() > 150  # red stays red through JPEG
  with pytest.raises(SensorFileError, match=r"CAM_L0.*does not exist"):
    agent_input.load_image(-1, "CAM_L0")


def test_lidar_pcd_binary_and_ascii(tmp_path):
  points = np.arange(18, dtype=np.float32).reshape(3, 6)
  header = (
    "VERSION 0.7\nFIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 4 4\n"
    "TYPE F F F F F F\nCOUNT 1 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\n"
  )
  binary = tmp_path / "b.pcd"
  binary.write_bytes((header + "DATA binary\n").encode() + points.tobytes())
  np.testing.assert_array_equal(sensors.load_lidar_pcd(binary), points.T)
  ascii_file = tmp_path / "a.pcd"
  rows = "\n".join(" ".join(str(v) for v in row) for row in points)
  ascii_file.write_text(header + "DATA ascii\n" + rows + "\n")
  np.testing.assert_array_equal(sensors.load_lidar_pcd(ascii_file), points.T)
  with pytest.raises(SensorFileError, match="data bytes"):
    binary.write_bytes((header + "DATA binary\n").encode() + points.tobytes()[:10])
    sensors.load_lidar_pcd(binary)
  with pytest.raises(SensorFileError, match="does not exist"):
    sensors.load_lidar_pcd(tmp_path / "none.pcd")
