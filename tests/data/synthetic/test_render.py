"""The synthetic cameras: pinhole geometry worked out by hand, and their JPEG encoding."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from drivefuture_jax.data.synthetic import render


def _project(cam: render.Camera, point: np.ndarray) -> np.ndarray:
  """Pixel (u, v) of an ego-frame point, from the camera's sensor2lidar pose and intrinsics."""
  p = cam.rotation.T @ (point - cam.translation)
  uvw = cam.intrinsic @ p
  return uvw[:2] / uvw[2]


def test_cameras_are_right_handed_and_pitched_down_as_mounted():
  cams = render.make_cameras(320, 180)
  assert [c.name for c in cams] == list(render.CAMERA_NAMES)
  f = render.FOCAL_AT_1920 * 320 / 1920
  pitch = np.deg2rad(render.PITCH_DOWN_DEG)
  yaw_deg = dict(CAM_F0=0, CAM_L0=55, CAM_L1=90, CAM_L2=125, CAM_R0=-55, CAM_R1=-90, CAM_R2=-125)
  for cam in cams:
    np.testing.assert_allclose(cam.intrinsic, [[f, 0, 160], [0, f, 90], [0, 0, 1]])
    np.testing.assert_allclose(cam.rotation.T @ cam.rotation, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(cam.rotation), 1.0)
    # The optical axis (third column) points along the mount's yaw, `pitch` below level.
    yaw = np.arctan2(cam.rotation[1, 2], cam.rotation[0, 2])
    assert np.isclose(np.arcsin(-cam.rotation[2, 2]), pitch)
    assert np.isclose(np.rad2deg(yaw), yaw_deg.get(cam.name, 180.0)) or cam.name == "CAM_B0"
    assert (cam.width, cam.height) == (320, 180)
  front = cams[render.CAMERA_NAMES.index("CAM_F0")]
  ahead = front.translation + np.array([20.0, 0.0, 0.0])
  # Level ahead: the centre column, f * tan(pitch) above the centre row.
  level = _project(front, ahead)
  np.testing.assert_allclose(level, [160.0, 90.0 - f * np.tan(pitch)], atol=1e-9)
  # To the ego's left: left in the image, on the same row; lower: further down the image.
  left = _project(front, ahead + np.array([0.0, 2.0, 0.0]))
  below = _project(front, ahead - np.array([0.0, 0.0, 1.0]))
  assert left[0] < 160.0 and np.isclose(left[1], level[1]) and below[1] > level[1]
  back = cams[render.CAMERA_NAMES.index("CAM_B0")]
  np.testing.assert_allclose(back.rotation[:2, 2] / np.cos(pitch), [-1.0, 0.0], atol=1e-12)


def test_jpeg_is_deterministic_and_decodes_to_the_image():
  y, x = np.mgrid[0:36, 0:64]
  image = np.stack([x * 4, y * 7, np.full_like(x, 128)], -1).astype(np.uint8)
  data = render.encode_jpeg(image)
  assert data == render.encode_jpeg(image) and data[:2] == b"\xff\xd8"
  back = np.asarray(Image.open(io.BytesIO(data)))
  assert back.shape == image.shape
  assert np.abs(back.astype(int) - image).mean() < 3.0
