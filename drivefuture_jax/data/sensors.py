"""Sensor files: camera JPEGs decoded as NAVSIM decodes them, LiDAR point clouds (.pcd)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drivefuture_jax.data.errors import SensorFileError
from drivefuture_jax.data.logs import CameraInfo

# ---------------------------------------------------------------------------------------------
# Sensors


def load_camera_image(sensor_root: str | os.PathLike, camera: CameraInfo) -> np.ndarray:
  """Decodes one camera image as NAVSIM does (`np.array(PIL.Image.open(path))`).

  Args:
    sensor_root: the split's sensor-blob folder (`sensor_blobs/<split>`).
    camera: the camera of a frame.

  Returns:
    (H, W, 3) uint8 RGB image.

  Raises:
    SensorFileError: the file is absent or not a decodable image.
  """
  from PIL import Image, UnidentifiedImageError

  path = Path(sensor_root) / camera.data_path
  try:
    with Image.open(path) as image:
      return np.array(image.convert("RGB") if image.mode != "RGB" else image)
  except FileNotFoundError:
    raise SensorFileError(
      f"camera image {path} ({camera.name}) does not exist: download the sensor blobs of this "
      "split into OPENSCENE_DATA_ROOT/sensor_blobs/, or build features without cameras"
    ) from None
  except (UnidentifiedImageError, OSError, ValueError) as e:
    raise SensorFileError(
      f"camera image {path} ({camera.name}) cannot be decoded ({e}): download it again"
    ) from e


_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2"}
_PCD_TYPES |= {("I", 4): "<i4", ("I", 8): "<i8", ("U", 1): "<u1", ("U", 2): "<u2"}
_PCD_TYPES |= {("U", 4): "<u4", ("U", 8): "<u8"}


def load_lidar_pcd(path: str | os.PathLike) -> np.ndarray:
  """Reads a merged OpenScene point cloud (`.pcd`, ascii or binary).

  Args:
    path: the .pcd file (`sensor_blobs/<split>/<log>/MergedPointCloud/<token>.pcd`).

  Returns:
    (F, N) float32 points, F fields in file order (x, y, z, intensity, ring, lidar_id).

  Raises:
    SensorFileError: the file is absent or not a readable PCD file.
  """
  path = Path(path)
  try:
    data = path.read_bytes()
  except FileNotFoundError:
    raise SensorFileError(
      f"LiDAR file {path} does not exist: download the split's sensor blobs (MergedPointCloud) "
      "or build features without LiDAR"
    ) from None

  def bad(reason: str) -> SensorFileError:
    return SensorFileError(f"LiDAR file {path} is not a readable PCD file ({reason})")

  header: dict[str, list[str]] = {}
  offset = 0
  while True:
    end = data.find(b"\n", offset)
    if end < 0:
      raise bad("no DATA line in the header")
    line = data[offset:end].decode("ascii", "replace").strip()
    offset = end + 1
    if not line or line.startswith("#"):
      continue
    key, *values = line.split()
    header[key.upper()] = values
    if key.upper() == "DATA":
      break
  try:
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    points = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0])
    kind = header["DATA"][0].lower()
  except (KeyError, IndexError, ValueError) as e:
    raise bad(f"header field {e} missing or malformed") from None
  if not (len(fields) == len(sizes) == len(types) == len(counts)) or points < 0:
    raise bad("FIELDS, SIZE, TYPE and COUNT disagree")
  if any(c != 1 for c in counts):
    raise bad("fields with COUNT > 1 are not supported")
  try:
    dtype = np.dtype(
      [(f"f{i}", _PCD_TYPES[(t, s)]) for i, (t, s) in enumerate(zip(types, sizes, strict=True))]
    )
  except KeyError as e:
    raise bad(f"unknown field type {e}") from None
  body = data[offset:]
  if kind == "binary":
    if len(body) < points * dtype.itemsize:
      raise bad(f"{len(body)} data bytes for {points} points of {dtype.itemsize} bytes")
    table = np.frombuffer(body, dtype=dtype, count=points)
    return np.stack([table[name].astype(np.float32) for name in dtype.names], axis=0)
  if kind == "ascii":
    try:
      rows = np.array(body.decode("ascii").split(), dtype=np.float64)
      return rows.reshape(points, len(fields)).T.astype(np.float32)
    except (UnicodeDecodeError, ValueError) as e:
      raise bad(f"ascii body does not hold {points} x {len(fields)} numbers ({e})") from None
  raise bad(f"DATA {kind} is not supported (ascii or binary only)")
