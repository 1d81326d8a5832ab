"""NAVSIM / OpenScene on-disk formats: errors, data roots, log pickles, sensor files, yaw.

A log pickle `navsim_logs/<split>/<log_name>.pkl` is a list of frame dicts at 2 Hz (one per
keyframe). `parse_frame` turns one dict into a frozen `LogFrame` of numpy arrays holding every key
NAVSIM reads; `load_log` does it for a whole file. Images and LiDAR sweeps stay on disk until asked
for (`load_camera_image`, `load_lidar_pcd`).

Conventions: poses are (x, y, yaw) of the rear axle in the map's projected frame ("global"), yaw
from the (w, x, y, z) quaternion as pyquaternion's `yaw_pitch_roll[0]` computes it; annotations are
in the ego frame of their own frame. Shapes by name: N boxes, L traffic lights, P poses.

Every failure on bad input is a `NavsimDataError` (a `ValueError`) that names the file or token and
says what to do.
"""

from __future__ import annotations

import copyreg
import dataclasses
import io
import os
import pickle
import pickletools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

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

ENV_OPENSCENE_DATA_ROOT = "OPENSCENE_DATA_ROOT"
ENV_NUPLAN_MAPS_ROOT = "NUPLAN_MAPS_ROOT"
ENV_NAVSIM_EXP_ROOT = "NAVSIM_EXP_ROOT"
ENV_NAVSIM_DEVKIT_ROOT = "NAVSIM_DEVKIT_ROOT"


# ---------------------------------------------------------------------------------------------
# Errors


class NavsimDataError(ValueError):
  """Base class of every data-layer error: bad or missing NAVSIM/OpenScene/nuPlan input."""


class DataRootError(NavsimDataError):
  """An environment variable is unset or points at a folder that does not exist."""


class LogFileError(NavsimDataError):
  """A log or scene pickle is missing, truncated or not in the OpenScene format."""


class FrameFormatError(LogFileError):
  """A frame dict lacks a key NAVSIM reads, or a value has the wrong type or shape."""


class SensorFileError(NavsimDataError):
  """A camera image or LiDAR file is absent or cannot be decoded."""


class MapError(NavsimDataError):
  """A nuPlan map is not installed, is corrupt, or lacks a layer or column."""


class RouteError(NavsimDataError):
  """A scene has no route, or a route id is not a roadblock of its map."""


class SplitError(NavsimDataError):
  """A split name or split file cannot be resolved or is malformed."""


class SceneTokenError(NavsimDataError):
  """A token was asked for that the loaded split does not hold."""


# ---------------------------------------------------------------------------------------------
# Data roots


def _env_path(environ: Mapping[str, str], name: str) -> Path | None:
  value = environ.get(name)
  return Path(value).expanduser() if value else None


@dataclasses.dataclass(frozen=True)
class NavsimPaths:
  """The data roots NAVSIM's documentation asks for, read once from the environment.

  Any root may be unset; the accessors raise `DataRootError` naming the variable and what to set
  it to when a path below an unset or absent root is asked for.

  Attributes:
    openscene_data_root: `$OPENSCENE_DATA_ROOT` (navsim_logs/, sensor_blobs/, *_two_stage/).
    nuplan_maps_root: `$NUPLAN_MAPS_ROOT` (nuplan-maps-v1.0.json, <location>/<version>/map.gpkg).
    navsim_exp_root: `$NAVSIM_EXP_ROOT` (metric and training caches, evaluation outputs).
    navsim_devkit_root: `$NAVSIM_DEVKIT_ROOT` (a NAVSIM checkout; official split files).
  """

  openscene_data_root: Path | None = None
  nuplan_maps_root: Path | None = None
  navsim_exp_root: Path | None = None
  navsim_devkit_root: Path | None = None

  @classmethod
  def from_env(cls, environ: Mapping[str, str] | None = None) -> NavsimPaths:
    """Reads the four roots from `environ` (default `os.environ`); unset ones stay None."""
    env = os.environ if environ is None else environ
    return cls(
      openscene_data_root=_env_path(env, ENV_OPENSCENE_DATA_ROOT),
      nuplan_maps_root=_env_path(env, ENV_NUPLAN_MAPS_ROOT),
      navsim_exp_root=_env_path(env, ENV_NAVSIM_EXP_ROOT),
      navsim_devkit_root=_env_path(env, ENV_NAVSIM_DEVKIT_ROOT),
    )

  @staticmethod
  def _require(root: Path | None, variable: str, what: str) -> Path:
    if root is None:
      raise DataRootError(f"{variable} is not set: export {variable}=<{what}>")
    if not root.is_dir():
      raise DataRootError(f"{variable}={root} is not a folder: point {variable} at {what}")
    return root

  def require_openscene(self) -> Path:
    """Returns `$OPENSCENE_DATA_ROOT`, checked to be a folder."""
    return self._require(
      self.openscene_data_root,
      ENV_OPENSCENE_DATA_ROOT,
      "the folder holding navsim_logs/ and sensor_blobs/",
    )

  def require_maps(self) -> Path:
    """Returns `$NUPLAN_MAPS_ROOT`, checked to be a folder."""
    return self._require(
      self.nuplan_maps_root,
      ENV_NUPLAN_MAPS_ROOT,
      "the nuPlan maps folder holding nuplan-maps-v1.0.json",
    )

  def require_exp(self) -> Path:
    """Returns `$NAVSIM_EXP_ROOT`, created if it does not exist yet (outputs go there)."""
    if self.navsim_exp_root is None:
      raise DataRootError(
        f"{ENV_NAVSIM_EXP_ROOT} is not set: export {ENV_NAVSIM_EXP_ROOT}=<a writable folder for "
        "caches and evaluation outputs>"
      )
    self.navsim_exp_root.mkdir(parents=True, exist_ok=True)
    return self.navsim_exp_root

  def require_devkit(self) -> Path:
    """Returns `$NAVSIM_DEVKIT_ROOT`, checked to hold NAVSIM's split configuration."""
    root = self._require(
      self.navsim_devkit_root, ENV_NAVSIM_DEVKIT_ROOT, "a checkout of the NAVSIM repository"
    )
    if not self.navsim_split_config_dir().is_dir():
      raise DataRootError(
        f"{ENV_NAVSIM_DEVKIT_ROOT}={root} has no {self.navsim_split_config_dir()}: point "
        f"{ENV_NAVSIM_DEVKIT_ROOT} at the root of a NAVSIM checkout (the folder holding navsim/)"
      )
    return root

  def navsim_split_config_dir(self) -> Path:
    """NAVSIM's `train_test_split` config folder inside `$NAVSIM_DEVKIT_ROOT`."""
    root = self.navsim_devkit_root or Path(f"${ENV_NAVSIM_DEVKIT_ROOT}")
    return root / "navsim" / "planning" / "script" / "config" / "common" / "train_test_split"

  def _existing(self, path: Path, what: str) -> Path:
    if not path.is_dir():
      raise DataRootError(
        f"{path} does not exist: download or generate {what} there, or point "
        f"{ENV_OPENSCENE_DATA_ROOT} at the folder that holds it"
      )
    return path

  def navsim_logs(self, data_split: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/navsim_logs/<data_split>`, checked to exist."""
    path = self.require_openscene() / "navsim_logs" / data_split
    return self._existing(path, f"the {data_split!r} log pickles")

  def sensor_blobs(self, data_split: str, *, must_exist: bool = False) -> Path:
    """`$OPENSCENE_DATA_ROOT/sensor_blobs/<data_split>` (checked only when `must_exist`)."""
    path = self.require_openscene() / "sensor_blobs" / data_split
    return self._existing(path, f"the {data_split!r} sensor blobs") if must_exist else path

  def two_stage_root(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>` of a two-stage split (e.g. navhard_two_stage)."""
    return self._existing(self.require_openscene() / folder, f"the {folder!r} two-stage data")

  def synthetic_scenes(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>/synthetic_scene_pickles`, checked to exist."""
    path = self.two_stage_root(folder) / "synthetic_scene_pickles"
    return self._existing(path, f"the {folder!r} synthetic scene pickles")

  def synthetic_sensor_blobs(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>/sensor_blobs` (images of the synthetic scenes)."""
    return self.require_openscene() / folder / "sensor_blobs"

  def metric_cache(self) -> Path:
    """`$NAVSIM_EXP_ROOT/metric_cache`."""
    return self.require_exp() / "metric_cache"

  def training_cache(self) -> Path:
    """`$NAVSIM_EXP_ROOT/training_cache`."""
    return self.require_exp() / "training_cache"


# ---------------------------------------------------------------------------------------------
# Pickles without arbitrary code: numpy arrays, builtins, and stand-ins for nuPlan/NAVSIM classes


class OpaqueObject:
  """Stand-in for an object of a nuPlan/NAVSIM class found in a pickle (no devkit installed).

  Attributes:
    args: positional arguments the pickle constructed it with.
    state: the state the pickle restored (usually the attribute dict).
  """

  module = ""
  qualname = ""
  args: tuple = ()
  state: Any = None

  def __new__(cls, *args: Any, **kwargs: Any) -> OpaqueObject:
    obj = super().__new__(cls)
    obj.args = args
    obj.state = None
    return obj

  def __init__(self, *args: Any, **kwargs: Any) -> None:
    self.args = args

  def __setstate__(self, state: Any) -> None:
    self.state = state

  def attribute(self, name: str, default: Any = None) -> Any:
    """An attribute from the restored state (dict, or a (dict, slots) pair), else `default`."""
    state = self.state
    if isinstance(state, tuple) and len(state) == 2:
      merged = {}
      for part in state:
        if isinstance(part, dict):
          merged.update(part)
      state = merged
    if isinstance(state, dict):
      return state.get(name, default)
    return default

  def __repr__(self) -> str:
    return f"OpaqueObject({self.module}.{self.qualname})"


_OPAQUE_MODULES = ("nuplan", "navsim", "pyquaternion")
_OPAQUE_CLASSES: dict[tuple[str, str], type] = {}
_ALLOWED_GLOBALS = {
  ("builtins", name)
  for name in (
    "object",
    "set",
    "frozenset",
    "list",
    "tuple",
    "dict",
    "complex",
    "slice",
    "bytearray",
    "range",
    "bool",
    "int",
    "float",
    "str",
    "bytes",
  )
} | {
  ("copyreg", "_reconstructor"),
  ("copyreg", "__newobj__"),
  ("collections", "OrderedDict"),
  ("collections", "defaultdict"),
  ("pathlib", "Path"),
  ("pathlib", "PosixPath"),
  ("pathlib", "PurePosixPath"),
  ("pathlib._local", "Path"),
  ("pathlib._local", "PosixPath"),
}
_NUMPY_FUNCTIONS = {"_reconstruct", "scalar", "_frombuffer"}


class _SafeUnpickler(pickle.Unpickler):
  """Unpickler that builds numpy arrays and plain containers and never calls other code."""

  def find_class(self, module: str, name: str) -> Any:
    if (module, name) in _ALLOWED_GLOBALS:
      if module == "copyreg":
        return getattr(copyreg, name)
      return super().find_class(module, name)
    top = module.split(".")[0]
    if top == "numpy":
      obj = super().find_class(module, name)
      # Arrays, dtypes and scalar types only (not e.g. np.memmap, which would open files).
      is_data_type = isinstance(obj, type) and (
        obj is np.ndarray or issubclass(obj, np.generic | np.dtype)
      )
      if is_data_type or name in _NUMPY_FUNCTIONS:
        return obj
    if top in _OPAQUE_MODULES:
      key = (module, name)
      if key not in _OPAQUE_CLASSES:
        _OPAQUE_CLASSES[key] = type(
          name.split(".")[-1], (OpaqueObject,), {"module": module, "qualname": name}
        )
      return _OPAQUE_CLASSES[key]
    raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a data pickle")


def numpy1_pickle(obj) -> bytes:
  """Pickle bytes that numpy 1.x and numpy 2.x both load (NAVSIM pins numpy 1.23/1.24).

  Used for every pickle we write in NAVSIM's formats: logs, stage-two scenes, submission.pkl.

  numpy 2 pickles its arrays and scalars by reference to `numpy._core.multiarray`, a module
  numpy 1 does not have (`ModuleNotFoundError: No module named 'numpy._core'` in NAVSIM's
  `filter_scenes`). Real OpenScene pickles name `numpy.core.multiarray`, which numpy 2 still
  resolves without a warning. Protocol 3 writes every global as a text GLOBAL opcode, so the
  module names can be rewritten in place (no length prefixes or frames to fix).

  Args:
    obj: the object to pickle.

  Returns:
    The pickle (protocol 3), every `numpy._core` global renamed to `numpy.core`.
  """
  data = pickle.dumps(obj, protocol=3)
  parts, last = [], 0
  for op, arg, pos in pickletools.genops(data):
    if op.name != "GLOBAL" or not arg.startswith("numpy._core"):
      continue
    module, name = arg.split(" ", 1)
    parts.append(data[last:pos])
    parts.append(b"c" + ("numpy.core" + module[len("numpy._core") :]).encode() + b"\n")
    parts.append(name.encode() + b"\n")
    last = pos + len(module) + len(name) + 3
  parts.append(data[last:])
  return b"".join(parts)


def load_pickle(path: str | os.PathLike, *, what: str = "log") -> Any:
  """Reads a NAVSIM data pickle without running code from it.

  Args:
    path: the pickle file.
    what: what the file is, for the error message ("log", "synthetic scene").

  Returns:
    The unpickled object; objects of nuPlan/NAVSIM classes come back as `OpaqueObject`s.

  Raises:
    LogFileError: the file is absent, truncated or not a data pickle.
  """
  path = Path(path)
  try:
    data = path.read_bytes()
  except FileNotFoundError:
    raise LogFileError(
      f"{what} file {path} does not exist: download or generate it, or check the split's data "
      "folder and OPENSCENE_DATA_ROOT"
    ) from None
  except OSError as e:
    raise LogFileError(f"{what} file {path} cannot be read ({e}): check its permissions") from e
  try:
    return _SafeUnpickler(io.BytesIO(data)).load()
  except Exception as e:  # noqa: BLE001 - a malformed pickle can raise almost anything
    raise LogFileError(
      f"{what} file {path} is not a readable pickle ({type(e).__name__}: {e}); it is truncated "
      "or corrupt: download or generate it again"
    ) from e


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
