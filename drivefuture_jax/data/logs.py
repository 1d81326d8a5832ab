"""OpenScene log pickles: frames, cameras, annotations, traffic lights, yaw.

A log pickle `navsim_logs/<split>/<log_name>.pkl` is a list of frame dicts at 2 Hz (one per
keyframe). `parse_frame` turns one dict into a frozen `LogFrame` of numpy arrays holding every key
NAVSIM reads; `load_log` does it for a whole file. Images and LiDAR sweeps stay on disk until asked
for (`drivefuture_jax.data.sensors`).

Conventions: poses are (x, y, yaw) of the rear axle in the map's projected frame ("global"), yaw
from the (w, x, y, z) quaternion as pyquaternion's `yaw_pitch_roll[0]` computes it; annotations are
in the ego frame of their own frame. Shapes by name: N boxes, L traffic lights, P poses.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from drivefuture_jax.data.errors import FrameFormatError, LogFileError
from drivefuture_jax.data.pickles import OpaqueObject, load_pickle

CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
"""The 8 OpenScene cameras; every frame's `cams` dict must hold all of them."""

CAMERA_KEYS = (
  "data_path",
  "sensor2lidar_rotation",
  "sensor2lidar_translation",
  "cam_intrinsic",
  "distortion",
)
ANNOTATION_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
FRAME_KEYS = (
  "token",
  "timestamp",
  "log_name",
  "scene_token",
  "map_location",
  "ego2global_translation",
  "ego2global_rotation",
  "ego_dynamic_state",
  "driving_command",
  "roadblock_ids",
  "traffic_lights",
  "cams",
  "lidar_path",
)
"""Keys NAVSIM reads from each frame dict (`anns` is optional: hidden test data has none)."""

NAVSIM_INTERVAL_LENGTH = 0.5
"""Seconds between two keyframes (2 Hz)."""

SYNTHETIC_TOKEN_LENGTH = 17
"""Stage-2 (synthetic) scene tokens have 17 hex characters, original ones 16."""

# ---------------------------------------------------------------------------------------------
# Quaternions (SE(2) frame changes are in drivefuture_jax.geometry)


def quaternion_yaw(quaternion: Any) -> np.ndarray:
  """Yaw of (w, x, y, z) quaternions, as pyquaternion's `yaw_pitch_roll[0]` (NAVSIM's yaw).

  Args:
    quaternion: (..., 4) quaternions (w, x, y, z); normalised first, as pyquaternion does.

  Returns:
    (...) yaw in radians, in [-pi, pi].
  """
  q = np.asarray(quaternion, dtype=np.float64)
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  q = q / np.where(norm > 0, norm, 1.0)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


# ---------------------------------------------------------------------------------------------
# Frames


@dataclasses.dataclass(frozen=True)
class CameraInfo:
  """Calibration and file of one camera in one frame.

  Attributes:
    name: camera name, e.g. "CAM_F0".
    data_path: image path relative to the sensor-blob folder of the split.
    sensor2lidar_rotation: (3, 3) camera-to-LiDAR rotation.
    sensor2lidar_translation: (3,) camera-to-LiDAR translation in metres.
    intrinsics: (3, 3) pinhole intrinsics `cam_intrinsic`.
    distortion: (D,) distortion coefficients as stored (D = 5 in OpenScene).
  """

  name: str
  data_path: str
  sensor2lidar_rotation: np.ndarray
  sensor2lidar_translation: np.ndarray
  intrinsics: np.ndarray
  distortion: np.ndarray


@dataclasses.dataclass(frozen=True)
class Annotations:
  """3D boxes of the tracked objects in one frame, in that frame's ego (rear-axle) frame.

  Attributes:
    boxes: (N, 7) float64 [x, y, z, length, width, height, yaw].
    names: (N,) str class names (vehicle, pedestrian, bicycle, traffic_cone, barrier, ...).
    velocities: (N, 3) float64 velocities in the ego frame.
    instance_tokens: (N,) str.
    track_tokens: (N,) str, stable over time for one object.
  """

  boxes: np.ndarray
  names: np.ndarray
  velocities: np.ndarray
  instance_tokens: np.ndarray
  track_tokens: np.ndarray

  @classmethod
  def empty(cls) -> Annotations:
    """No objects."""
    text = np.zeros((0,), dtype=np.str_)
    return cls(np.zeros((0, 7)), text, np.zeros((0, 3)), text, text)

  def __len__(self) -> int:
    return int(self.boxes.shape[0])


@dataclasses.dataclass(frozen=True)
class TrafficLights:
  """Traffic-light states of one frame, one per controlled lane connector.

  Attributes:
    lane_connector_ids: (L,) str map ids of the lane connectors (as the map's fids).
    is_red: (L,) bool, True where the light is red.
  """

  lane_connector_ids: np.ndarray
  is_red: np.ndarray

  @classmethod
  def empty(cls) -> TrafficLights:
    return cls(np.zeros((0,), dtype=np.str_), np.zeros((0,), dtype=bool))

  def red_ids(self) -> tuple[str, ...]:
    """Ids of the lane connectors whose light is red."""
    return tuple(str(i) for i in self.lane_connector_ids[self.is_red])

  def __len__(self) -> int:
    return int(self.is_red.shape[0])


@dataclasses.dataclass(frozen=True)
class LogFrame:
  """One 2 Hz keyframe with everything NAVSIM reads from it (global frame).

  Attributes:
    token: frame token (16 hex; 17 for synthetic frames).
    timestamp: microseconds.
    log_name: the log the frame belongs to.
    scene_token: the nuPlan scene token.
    map_location: nuPlan map location, e.g. "us-nv-las-vegas-strip".
    ego_pose: (3,) float64 global rear-axle pose (x, y, yaw).
    ego_velocity: (2,) float32 velocity (vx, vy) in the ego frame.
    ego_acceleration: (2,) float32 acceleration (ax, ay) in the ego frame.
    driving_command: (4,) int one-hot (left, forward, right, unknown).
    roadblock_ids: route roadblock / roadblock-connector ids (map fids as strings).
    traffic_lights: traffic-light states.
    annotations: boxes in the ego frame; None where the data hides them (private test).
    cameras: camera name -> calibration; log frames hold all 8, synthetic ones those stored.
    lidar_path: merged point cloud path relative to the sensor-blob folder, or None.
    ego_translation: (3,) ego2global translation, None for synthetic frames.
    ego_rotation: (4,) ego2global quaternion (w, x, y, z), None for synthetic frames.
  """

  token: str
  timestamp: int
  log_name: str
  scene_token: str
  map_location: str
  ego_pose: np.ndarray
  ego_velocity: np.ndarray
  ego_acceleration: np.ndarray
  driving_command: np.ndarray
  roadblock_ids: tuple[str, ...]
  traffic_lights: TrafficLights
  annotations: Annotations | None
  cameras: Mapping[str, CameraInfo]
  lidar_path: str | None
  ego_translation: np.ndarray | None = None
  ego_rotation: np.ndarray | None = None


class _FrameReader:
  """Checks and converts the values of one frame dict, naming the frame in every error."""

  def __init__(self, where: str):
    self.where = where

  def fail(self, message: str) -> FrameFormatError:
    return FrameFormatError(
      f"{self.where}: {message}; the file is not in the OpenScene log format: regenerate it "
      "(or download it again)"
    )

  def get(self, mapping: Any, key: str) -> Any:
    if not isinstance(mapping, Mapping):
      raise self.fail(f"expected a dict holding {key!r}, got {type(mapping).__name__}")
    if key not in mapping:
      raise self.fail(f"key {key!r} is missing")
    return mapping[key]

  def text(self, value: Any, key: str, *, optional: bool = False) -> str | None:
    if value is None and optional:
      return None
    if isinstance(value, os.PathLike):
      value = os.fspath(value)
    if isinstance(value, bytes):
      value = value.decode("utf-8", "replace")
    if not isinstance(value, str | np.str_):
      raise self.fail(f"{key!r} should be a string, got {type(value).__name__}")
    return str(value)

  def integer(self, value: Any, key: str) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
      raise self.fail(f"{key!r} should be an integer, got {type(value).__name__}")
    return int(value)

  def array(
    self,
    value: Any,
    key: str,
    shape: tuple[int | None, ...],
    dtype: Any = np.float64,
  ) -> np.ndarray:
    if isinstance(value, str | bytes | Mapping) or value is None:
      raise self.fail(f"{key!r} should be a numeric array of shape {shape}, got {value!r:.60}")
    try:
      arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as e:
      raise self.fail(f"{key!r} should be a numeric array of shape {shape} ({e})") from None
    if arr.ndim != len(shape) or any(
      s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
      raise self.fail(f"{key!r} has shape {arr.shape}, expected {shape}")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
      raise self.fail(f"{key!r} holds NaN or infinite values")
    return arr

  def strings(self, value: Any, key: str) -> np.ndarray:
    if isinstance(value, str | bytes | Mapping) or value is None:
      raise self.fail(f"{key!r} should be a list of strings, got {type(value).__name__}")
    try:
      items = list(value)
    except TypeError:
      raise self.fail(f"{key!r} should be a list of strings, got {type(value).__name__}") from None
    out = []
    for item in items:
      if isinstance(item, bytes):
        item = item.decode("utf-8", "replace")
      if not isinstance(item, str | np.str_ | int | np.integer) or isinstance(item, bool):
        raise self.fail(f"{key!r} holds {item!r:.40}, expected strings")
      out.append(str(item))
    return np.asarray(out, dtype=np.str_).reshape(-1)


def _parse_cameras(reader: _FrameReader, cams: Any, *, require_all: bool) -> dict[str, CameraInfo]:
  if not isinstance(cams, Mapping):
    raise reader.fail(f"'cams' should be a dict of the 8 cameras, got {type(cams).__name__}")
  cameras = {}
  for raw_name, cam in cams.items():
    name = str(raw_name).upper()
    if name not in CAMERA_NAMES:
      raise reader.fail(f"'cams' holds an unknown camera {raw_name!r}")
    if isinstance(cam, Mapping) and not cam and not require_all:
      continue  # a synthetic scene stores {} for a camera it has no image of
    where = f"cams[{raw_name!r}]"
    cameras[name] = CameraInfo(
      name=name,
      data_path=reader.text(reader.get(cam, "data_path"), f"{where}.data_path"),
      sensor2lidar_rotation=reader.array(
        reader.get(cam, "sensor2lidar_rotation"), f"{where}.sensor2lidar_rotation", (3, 3)
      ),
      sensor2lidar_translation=reader.array(
        reader.get(cam, "sensor2lidar_translation"), f"{where}.sensor2lidar_translation", (3,)
      ),
      intrinsics=reader.array(reader.get(cam, "cam_intrinsic"), f"{where}.cam_intrinsic", (3, 3)),
      distortion=reader.array(reader.get(cam, "distortion"), f"{where}.distortion", (None,)),
    )
  if require_all:
    missing = [c for c in CAMERA_NAMES if c not in cameras]
    if missing:
      raise reader.fail(f"'cams' lacks cameras {missing} (NAVSIM needs all 8)")
  return cameras


def _parse_roadblocks(reader: _FrameReader, value: Any) -> tuple[str, ...]:
  if value is None:
    return ()
  return tuple(reader.strings(value, "roadblock_ids").tolist())


def _parse_traffic_lights(reader: _FrameReader, value: Any) -> TrafficLights:
  if value is None:
    return TrafficLights.empty()
  if isinstance(value, str | bytes | Mapping):
    raise reader.fail("'traffic_lights' should be a list of (lane_connector_id, is_red)")
  try:
    items = list(value)
  except TypeError:
    raise reader.fail("'traffic_lights' should be a list of (lane_connector_id, is_red)") from None
  ids, red = [], []
  for item in items:
    if isinstance(item, OpaqueObject):  # nuPlan TrafficLightStatusData
      item = (item.attribute("lane_connector_id"), _is_red_status(item.attribute("status")))
    if isinstance(item, str | bytes | Mapping) or not isinstance(item, Sequence | np.ndarray):
      raise reader.fail(f"traffic light {item!r:.40} is not (lane_connector_id, is_red)")
    if len(item) != 2:
      raise reader.fail(f"traffic light {item!r:.40} is not (lane_connector_id, is_red)")
    lane_connector_id, is_red = item
    if isinstance(lane_connector_id, bool) or not isinstance(
      lane_connector_id, int | np.integer | str | np.str_
    ):
      raise reader.fail(f"traffic light id {lane_connector_id!r:.40} is not an integer or string")
    if not isinstance(is_red, bool | np.bool_ | int | np.integer):
      raise reader.fail(f"traffic light state {is_red!r:.40} is not a bool")
    ids.append(str(lane_connector_id))
    red.append(bool(is_red))
  return TrafficLights(np.asarray(ids, dtype=np.str_).reshape(-1), np.asarray(red, dtype=bool))


def parse_traffic_lights(value: Any, *, where: str) -> TrafficLights:
  """Converts a frame's `traffic_lights` list of (lane_connector_id, is_red) pairs.

  nuPlan `TrafficLightStatusData` objects (as stage-2 pickles hold them) are accepted as well.

  Raises:
    FrameFormatError: an entry is not such a pair.
  """
  return _parse_traffic_lights(_FrameReader(where), value)


def _is_red_status(status: Any) -> bool:
  """nuPlan `TrafficLightStatusType` (RED = 2), pickled as an enum or as its value."""
  if isinstance(status, OpaqueObject):
    status = status.args[0] if status.args else status.attribute("_value_")
  if isinstance(status, int | np.integer) and not isinstance(status, bool):
    return int(status) == 2
  return False


def _parse_annotations(reader: _FrameReader, anns: Any, keys: Sequence[str]) -> Annotations:
  boxes_key, names_key, vel_key, inst_key, track_key = keys
  raw_boxes = reader.get(anns, boxes_key)
  boxes = reader.array(
    np.zeros((0, 7)) if _is_empty(raw_boxes) else raw_boxes, boxes_key, (None, 7)
  )
  n = boxes.shape[0]
  names = reader.strings(reader.get(anns, names_key), names_key)
  raw_vel = reader.get(anns, vel_key)
  velocities = reader.array(np.zeros((0, 3)) if _is_empty(raw_vel) else raw_vel, vel_key, (None, 3))
  instance_tokens = reader.strings(reader.get(anns, inst_key), inst_key)
  track_tokens = reader.strings(reader.get(anns, track_key), track_key)
  lengths = {
    boxes_key: n,
    names_key: len(names),
    vel_key: velocities.shape[0],
    inst_key: len(instance_tokens),
    track_key: len(track_tokens),
  }
  if len(set(lengths.values())) != 1:
    raise reader.fail(f"annotation fields have unequal lengths {lengths}")
  return Annotations(boxes, names, velocities, instance_tokens, track_tokens)


def _is_empty(value: Any) -> bool:
  if isinstance(value, list | tuple):
    return len(value) == 0
  return isinstance(value, np.ndarray) and value.size == 0


def parse_frame(raw: Any, *, where: str = "frame") -> LogFrame:
  """Converts one OpenScene log frame dict into a `LogFrame`.

  Args:
    raw: the frame dict as stored in `navsim_logs/<split>/<log>.pkl`.
    where: names the frame in errors, e.g. "navsim_logs/test/log.pkl frame 3".

  Returns:
    The frame, global ego pose computed as NAVSIM does.

  Raises:
    FrameFormatError: a key NAVSIM reads is missing or has the wrong type or shape.
  """
  r = _FrameReader(where)
  if not isinstance(raw, Mapping):
    raise r.fail(f"a frame should be a dict, got {type(raw).__name__}")
  translation = r.array(r.get(raw, "ego2global_translation"), "ego2global_translation", (3,))
  rotation = r.array(r.get(raw, "ego2global_rotation"), "ego2global_rotation", (4,))
  if not np.linalg.norm(rotation) > 0:
    raise r.fail("'ego2global_rotation' is the zero quaternion")
  dynamic = r.array(r.get(raw, "ego_dynamic_state"), "ego_dynamic_state", (4,))
  anns = raw.get("anns")
  return LogFrame(
    token=r.text(r.get(raw, "token"), "token"),
    timestamp=r.integer(r.get(raw, "timestamp"), "timestamp"),
    log_name=r.text(r.get(raw, "log_name"), "log_name"),
    scene_token=r.text(r.get(raw, "scene_token"), "scene_token"),
    map_location=r.text(r.get(raw, "map_location"), "map_location"),
    ego_pose=np.array([translation[0], translation[1], quaternion_yaw(rotation)]),
    ego_velocity=dynamic[:2].astype(np.float32),
    ego_acceleration=dynamic[2:].astype(np.float32),
    driving_command=r.array(r.get(raw, "driving_command"), "driving_command", (4,), np.int64),
    roadblock_ids=_parse_roadblocks(r, r.get(raw, "roadblock_ids")),
    traffic_lights=_parse_traffic_lights(r, r.get(raw, "traffic_lights")),
    annotations=None if anns is None else _parse_annotations(r, anns, ANNOTATION_KEYS),
    cameras=_parse_cameras(r, r.get(raw, "cams"), require_all=True),
    lidar_path=r.text(r.get(raw, "lidar_path"), "lidar_path", optional=True),
    ego_translation=translation,
    ego_rotation=rotation,
  )


def parse_synthetic_frame(raw: Any, *, log_name: str, map_location: str, where: str) -> LogFrame:
  """Converts one frame of a stage-2 scene pickle (NAVSIM's `Scene.save_to_disk`).

  Args:
    raw: {token, timestamp, roadblock_ids, traffic_lights, annotations, ego_status, lidar_path,
      camera_dict}.
    log_name: the scene's log name (from its metadata).
    map_location: the scene's map name (from its metadata).
    where: names the frame in errors.

  Returns:
    The frame; `ego_status.ego_pose` is global as NAVSIM stores it.

  Raises:
    FrameFormatError: a key is missing or has the wrong type or shape.
  """
  r = _FrameReader(where)
  if not isinstance(raw, Mapping):
    raise r.fail(f"a frame should be a dict, got {type(raw).__name__}")
  ego = r.get(raw, "ego_status")
  anns = r.get(raw, "annotations")
  annotations = None
  if anns is not None:
    annotations = _parse_annotations(
      r, anns, ("boxes", "names", "velocity_3d", "instance_tokens", "track_tokens")
    )
  return LogFrame(
    token=r.text(r.get(raw, "token"), "token"),
    timestamp=r.integer(r.get(raw, "timestamp"), "timestamp"),
    log_name=log_name,
    scene_token="",
    map_location=map_location,
    ego_pose=r.array(r.get(ego, "ego_pose"), "ego_status.ego_pose", (3,)),
    ego_velocity=r.array(r.get(ego, "ego_velocity"), "ego_status.ego_velocity", (2,), np.float32),
    ego_acceleration=r.array(
      r.get(ego, "ego_acceleration"), "ego_status.ego_acceleration", (2,), np.float32
    ),
    driving_command=r.array(
      r.get(ego, "driving_command"), "ego_status.driving_command", (4,), np.int64
    ),
    roadblock_ids=_parse_roadblocks(r, r.get(raw, "roadblock_ids")),
    traffic_lights=_parse_traffic_lights(r, r.get(raw, "traffic_lights")),
    annotations=annotations,
    cameras=_parse_cameras(r, r.get(raw, "camera_dict"), require_all=False),
    lidar_path=r.text(raw.get("lidar_path"), "lidar_path", optional=True) or None,
  )


def load_log_dicts(path: str | os.PathLike) -> list[Mapping[str, Any]]:
  """Reads a log pickle as NAVSIM does: a non-empty list of frame dicts, checked to be one.

  Raises:
    LogFileError: the file is missing, truncated, or not a list of frame dicts.
  """
  frames = load_pickle(path, what="log")
  if not isinstance(frames, list) or not frames:
    raise LogFileError(
      f"log file {path} holds {type(frames).__name__}, not a non-empty list of frame dicts: it "
      "is not an OpenScene log pickle; regenerate or download it again"
    )
  for index, frame in enumerate(frames):
    if not isinstance(frame, Mapping):
      raise FrameFormatError(
        f"log file {path} frame {index} is {type(frame).__name__}, not a dict: regenerate it"
      )
  return frames


def load_log(path: str | os.PathLike) -> tuple[LogFrame, ...]:
  """Reads and checks a whole log pickle.

  Args:
    path: `navsim_logs/<split>/<log_name>.pkl`.

  Returns:
    The frames in temporal order.

  Raises:
    LogFileError: the file is missing or unreadable; FrameFormatError for a malformed frame.
  """
  return tuple(
    parse_frame(raw, where=f"log file {path} frame {index}")
    for index, raw in enumerate(load_log_dicts(path))
  )
