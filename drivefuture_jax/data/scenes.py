"""Scenes: NAVSIM's SceneFilter windows over log frames, stage-2 synthetic scenes, agent input.

A scene is `num_history_frames + num_future_frames` consecutive frames of one log; its token is
the token of the current frame (index `num_history_frames - 1`). `filter_scenes` cuts the windows
exactly as NAVSIM's `filter_scenes` does (start every `frame_interval` frames, drop short windows,
drop windows whose current frame has no route, keep listed tokens only, stop at `max_scenes`) and
counts every window it drops. Stage-2 scenes of two-stage splits are separate pickles with 17-hex
tokens, linked to stage 1 through the final frame of a stage-1 window (`filter_synthetic_scenes`).

Shapes by name: H history frames, T future poses.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivefuture_jax import geometry
from drivefuture_jax.data.errors import (
  FrameFormatError,
  LogFileError,
  RouteError,
  SceneTokenError,
  SensorFileError,
)
from drivefuture_jax.data.logs import (
  SYNTHETIC_TOKEN_LENGTH,
  CameraInfo,
  LogFrame,
  TrafficLights,
  load_log_dicts,
  parse_frame,
  parse_synthetic_frame,
  parse_traffic_lights,
)
from drivefuture_jax.data.pickles import OpaqueObject, load_pickle
from drivefuture_jax.data.sensors import load_camera_image, load_lidar_pcd


def _token_tuple(values: Iterable[Any] | None, name: str) -> tuple[str, ...] | None:
  if values is None:
    return None
  if isinstance(values, str | bytes):
    raise ValueError(f"SceneFilter.{name} should be a list of strings, got a single string")
  return tuple(str(v) for v in values)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneFilter:
  """NAVSIM's scene filter (`navsim.common.dataclasses.SceneFilter`), same fields and defaults.

  Attributes:
    num_history_frames: frames up to and including the current one (>= 1).
    num_future_frames: frames after the current one (>= 0).
    frame_interval: stride between window starts; None means `num_frames` (no overlap).
    has_route: drop windows whose current frame has no roadblock ids.
    max_scenes: stop after this many scenes.
    log_names: only these logs (file stem), None for all.
    tokens: only scenes whose current-frame token is listed, None for all.
    include_synthetic_scenes: also load stage-2 synthetic scenes.
    synthetic_scene_tokens: load exactly these synthetic scenes (by initial token).
    reactive_synthetic_initial_tokens: the synthetic scenes with reactive agents.
    non_reactive_synthetic_initial_tokens: the synthetic scenes with non-reactive agents.
  """

  num_history_frames: int = 4
  num_future_frames: int = 10
  frame_interval: int | None = None
  has_route: bool = True
  max_scenes: int | None = None
  log_names: tuple[str, ...] | None = None
  tokens: tuple[str, ...] | None = None
  include_synthetic_scenes: bool = False
  synthetic_scene_tokens: tuple[str, ...] | None = None
  reactive_synthetic_initial_tokens: tuple[str, ...] | None = None
  non_reactive_synthetic_initial_tokens: tuple[str, ...] | None = None

  def __post_init__(self):
    for name in ("num_history_frames", "num_future_frames"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"SceneFilter.{name} should be an integer, got {value!r}")
    if self.num_history_frames < 1:
      raise ValueError(
        f"SceneFilter.num_history_frames must be >= 1, got {self.num_history_frames}"
      )
    if self.num_future_frames < 0:
      raise ValueError(f"SceneFilter.num_future_frames must be >= 0, got {self.num_future_frames}")
    if self.frame_interval is None:
      object.__setattr__(self, "frame_interval", self.num_frames)
    if isinstance(self.frame_interval, bool) or not isinstance(
      self.frame_interval, int | np.integer
    ):
      raise ValueError(
        f"SceneFilter.frame_interval should be an integer, got {self.frame_interval!r}"
      )
    if self.frame_interval < 1:
      raise ValueError(f"SceneFilter.frame_interval must be >= 1, got {self.frame_interval}")
    if self.max_scenes is not None and self.max_scenes < 1:
      raise ValueError(f"SceneFilter.max_scenes must be >= 1 or None, got {self.max_scenes}")
    for name in (
      "log_names",
      "tokens",
      "synthetic_scene_tokens",
      "reactive_synthetic_initial_tokens",
      "non_reactive_synthetic_initial_tokens",
    ):
      object.__setattr__(self, name, _token_tuple(getattr(self, name), name))

  @property
  def num_frames(self) -> int:
    """Frames per scene: `num_history_frames + num_future_frames`."""
    return self.num_history_frames + self.num_future_frames

  @property
  def current_index(self) -> int:
    """Index of the current frame inside a window."""
    return self.num_history_frames - 1


@dataclasses.dataclass
class FilterReport:
  """What `filter_scenes` read, kept and dropped (NAVSIM drops the same windows silently).

  Attributes:
    logs_read: log pickles opened.
    windows: windows cut.
    too_short: windows shorter than `num_frames` (the end of each log).
    no_route: windows whose current frame has no roadblock ids (`has_route`).
    not_listed: windows whose token is not in `tokens`.
    kept: scenes kept.
    missing_tokens: listed tokens that no kept window carries.
    synthetic_read: stage-2 scene pickles opened.
    synthetic_kept: stage-2 scenes kept.
  """

  logs_read: int = 0
  windows: int = 0
  too_short: int = 0
  no_route: int = 0
  not_listed: int = 0
  kept: int = 0
  missing_tokens: tuple[str, ...] = ()
  synthetic_read: int = 0
  synthetic_kept: int = 0

  def summary(self) -> str:
    """One line for logs and reports."""
    text = (
      f"{self.kept} scenes from {self.logs_read} logs ({self.windows} windows; skipped "
      f"{self.too_short} too short, {self.no_route} without route, {self.not_listed} not listed)"
    )
    if self.missing_tokens:
      text += f"; {len(self.missing_tokens)} listed tokens not found"
    if self.synthetic_read:
      text += f"; {self.synthetic_kept} of {self.synthetic_read} synthetic scenes"
    return text


@dataclasses.dataclass(frozen=True)
class SceneWindow:
  """One filtered window of raw frame dicts (as NAVSIM keeps them until a scene is asked for).

  Attributes:
    token: the current-frame token (the scene token).
    log_path: the log pickle.
    frames: the window's raw frame dicts.
    final_frame_token: token of the window's last frame (links stage-2 scenes).
  """

  token: str
  log_path: Path
  frames: tuple[Mapping[str, Any], ...]
  final_frame_token: str


def _frame_text(frame: Mapping[str, Any], key: str, where: str) -> str:
  value = frame.get(key) if isinstance(frame, Mapping) else None
  if not isinstance(value, str):
    raise FrameFormatError(
      f"{where}: {key!r} is {'missing' if value is None else type(value).__name__}, expected a "
      "string; the file is not in the OpenScene log format: regenerate it"
    )
  return value


def _has_route(frame: Mapping[str, Any], where: str) -> bool:
  if "roadblock_ids" not in frame:
    raise FrameFormatError(
      f"{where}: key 'roadblock_ids' is missing; the file is not in the OpenScene log format: "
      "regenerate it"
    )
  ids = frame["roadblock_ids"]
  if ids is None:
    return False
  try:
    return len(ids) > 0
  except TypeError:
    raise FrameFormatError(
      f"{where}: 'roadblock_ids' is {type(ids).__name__}, expected a list of ids"
    ) from None


def list_logs(log_dir: str | os.PathLike) -> list[Path]:
  """The log pickles of a `navsim_logs/<split>` folder, sorted by name.

  Raises:
    LogFileError: the folder does not exist.
  """
  log_dir = Path(log_dir)
  if not log_dir.is_dir():
    raise LogFileError(
      f"log folder {log_dir} does not exist: download or generate the split's logs, or check "
      "OPENSCENE_DATA_ROOT and the split's data_split"
    )
  return sorted(p for p in log_dir.iterdir() if p.suffix == ".pkl" and p.is_file())


def filter_scenes(
  log_dir: str | os.PathLike, scene_filter: SceneFilter
) -> tuple[dict[str, SceneWindow], FilterReport]:
  """Cuts scene windows from the logs of one folder with NAVSIM's semantics.

  Args:
    log_dir: `navsim_logs/<data_split>`.
    scene_filter: the filter.

  Returns:
    (windows by scene token in load order, report of what was kept and skipped).

  Raises:
    LogFileError: a log is missing, truncated or malformed.
  """
  report = FilterReport()
  windows: dict[str, SceneWindow] = {}
  paths = list_logs(log_dir)
  if scene_filter.log_names is not None:
    wanted = set(scene_filter.log_names)
    paths = [p for p in paths if p.stem in wanted]
  wanted_tokens = None if scene_filter.tokens is None else set(scene_filter.tokens)
  n, h, step = scene_filter.num_frames, scene_filter.current_index, scene_filter.frame_interval
  for path in paths:
    frames = load_log_dicts(path)
    report.logs_read += 1
    for start in range(0, len(frames), step):
      window = frames[start : start + n]
      report.windows += 1
      if len(window) < n:
        report.too_short += 1
        continue
      where = f"log file {path} frame {start + h}"
      if scene_filter.has_route and not _has_route(window[h], where):
        report.no_route += 1
        continue
      token = _frame_text(window[h], "token", where)
      if wanted_tokens is not None and token not in wanted_tokens:
        report.not_listed += 1
        continue
      final = _frame_text(window[n - 1], "token", f"log file {path} frame {start + n - 1}")
      windows[token] = SceneWindow(token, path, tuple(window), final)
      if scene_filter.max_scenes is not None and len(windows) >= scene_filter.max_scenes:
        break
    if scene_filter.max_scenes is not None and len(windows) >= scene_filter.max_scenes:
      break
  report.kept = len(windows)
  if wanted_tokens is not None and scene_filter.max_scenes is None:
    report.missing_tokens = tuple(sorted(wanted_tokens - set(windows)))
  return windows, report


@dataclasses.dataclass(frozen=True)
class SceneMetadata:
  """NAVSIM's `SceneMetadata`.

  Attributes:
    log_name: log of the scene.
    scene_token: nuPlan scene token of the current frame.
    map_name: map location.
    initial_token: the scene token used everywhere (current-frame token).
    num_history_frames: frames up to and including the current one.
    num_future_frames: frames after it.
    corresponding_original_scene: for synthetic scenes, the original log frame with the same
      timestamp (not the stage-1 scene token); None for original scenes.
    corresponding_original_initial_token: for synthetic scenes, the original scene's initial
      token; None for original scenes.
  """

  log_name: str
  scene_token: str
  map_name: str
  initial_token: str
  num_history_frames: int
  num_future_frames: int
  corresponding_original_scene: str | None = None
  corresponding_original_initial_token: str | None = None


@dataclasses.dataclass(frozen=True)
class AgentInput:
  """What the planner sees: the history frames, poses relative to the current frame.

  Attributes:
    ego_poses: (H, 3) float32 (x, y, heading) relative to the current frame (last row zero).
    ego_velocities: (H, 2) float32 ego-frame velocities.
    ego_accelerations: (H, 2) float32 ego-frame accelerations.
    driving_commands: (H, 4) int one-hot commands.
    cameras: per history frame, camera name -> calibration.
    lidar_paths: per history frame, the point cloud path (relative) or None.
    sensor_root: folder the camera and LiDAR paths are relative to, None without sensors.
  """

  ego_poses: np.ndarray
  ego_velocities: np.ndarray
  ego_accelerations: np.ndarray
  driving_commands: np.ndarray
  cameras: tuple[Mapping[str, CameraInfo], ...]
  lidar_paths: tuple[str | None, ...]
  sensor_root: Path | None

  def load_image(self, frame_index: int, camera: str) -> np.ndarray:
    """Decodes one history image: (H_img, W_img, 3) uint8. Frame -1 is the current frame."""
    return _load_image(self.sensor_root, self.cameras[frame_index], camera)


def _load_image(sensor_root: Path | None, cameras: Mapping[str, CameraInfo], name: str):
  if sensor_root is None:
    raise SensorFileError("this scene was loaded without a sensor folder: pass sensor_root")
  if name not in cameras:
    raise SensorFileError(
      f"camera {name!r} has no data in this frame (stored: {sorted(cameras)}); load another camera"
    )
  return load_camera_image(sensor_root, cameras[name])


@dataclasses.dataclass(frozen=True)
class Scene:
  """A scene: metadata and its frames in the global frame (NAVSIM's `Scene`, without a map API).

  Attributes:
    metadata: scene metadata.
    frames: `num_history_frames + num_future_frames` frames (fewer for stage-2 scenes).
    sensor_root: folder the sensor paths of the frames are relative to, or None.
    extended_traffic_lights: stage-2 only: traffic-light states after the scene ends.
    extended_detections_tracks: stage-2 only: future detections as stored (opaque objects).
  """

  metadata: SceneMetadata
  frames: tuple[LogFrame, ...]
  sensor_root: Path | None = None
  extended_traffic_lights: tuple[TrafficLights, ...] | None = None
  extended_detections_tracks: Any = None

  @property
  def token(self) -> str:
    return self.metadata.initial_token

  @property
  def is_synthetic(self) -> bool:
    """Stage-2 synthetic scenes have 17-character tokens (as NAVSIM's metric cache tests)."""
    return len(self.metadata.initial_token) == SYNTHETIC_TOKEN_LENGTH

  @property
  def current_frame(self) -> LogFrame:
    return self.frames[self.metadata.num_history_frames - 1]

  def global_poses(self) -> np.ndarray:
    """(F, 3) float64 global rear-axle poses of all frames."""
    return np.stack([f.ego_pose for f in self.frames])

  def future_trajectory(self, num_poses: int | None = None) -> np.ndarray:
    """The human future trajectory in the current rear-axle frame (`get_future_trajectory`).

    Args:
      num_poses: poses after the current frame, default `num_future_frames`.

    Returns:
      (T, 3) float64 (x, y, heading), one pose per 0.5 s.
    """
    h = self.metadata.num_history_frames
    num_poses = self.metadata.num_future_frames if num_poses is None else num_poses
    if h + num_poses > len(self.frames):
      raise ValueError(
        f"scene {self.token} has {len(self.frames) - h} future frames, {num_poses} asked for"
      )
    poses = self.global_poses()
    return geometry.global_to_local(poses[h : h + num_poses], poses[h - 1])

  def history_trajectory(self) -> np.ndarray:
    """(H, 3) float64 history poses relative to the current frame (`get_history_trajectory`)."""
    h = self.metadata.num_history_frames
    poses = self.global_poses()
    return geometry.global_to_local(poses[:h], poses[h - 1])

  def agent_input(self) -> AgentInput:
    """The planner's input: history frames with poses relative to the current frame."""
    h = self.metadata.num_history_frames
    history = self.frames[:h]
    return AgentInput(
      ego_poses=self.history_trajectory().astype(np.float32),
      ego_velocities=np.stack([f.ego_velocity for f in history]).astype(np.float32),
      ego_accelerations=np.stack([f.ego_acceleration for f in history]).astype(np.float32),
      driving_commands=np.stack([f.driving_command for f in history]),
      cameras=tuple(f.cameras for f in history),
      lidar_paths=tuple(f.lidar_path for f in history),
      sensor_root=self.sensor_root,
    )

  def load_image(self, frame_index: int, camera: str) -> np.ndarray:
    """Decodes the image of `camera` in frame `frame_index`: (H_img, W_img, 3) uint8."""
    return _load_image(self.sensor_root, self.frames[frame_index].cameras, camera)

  def load_lidar(self, frame_index: int) -> np.ndarray:
    """Reads the merged point cloud of frame `frame_index`: (6, N) float32."""
    path = self.frames[frame_index].lidar_path
    if path is None or self.sensor_root is None:
      raise SensorFileError(f"scene {self.token} frame {frame_index} has no LiDAR file")
    return load_lidar_pcd(self.sensor_root / path)

  def require_route(self) -> tuple[str, ...]:
    """The current frame's roadblock ids.

    Raises:
      RouteError: the current frame has no route.
    """
    ids = self.current_frame.roadblock_ids
    if not ids:
      raise RouteError(
        f"scene {self.token} (log {self.metadata.log_name}) has no route (roadblock_ids is "
        "empty): keep has_route=True in the scene filter, or skip this token"
      )
    return ids


def scene_from_window(
  window: SceneWindow, scene_filter: SceneFilter, sensor_root: Path | None = None
) -> Scene:
  """Builds a `Scene` from a filtered window (NAVSIM's `Scene.from_scene_dict_list`).

  Raises:
    FrameFormatError: a frame of the window is malformed.
  """
  h = scene_filter.num_history_frames
  frames = tuple(
    parse_frame(raw, where=f"log file {window.log_path} scene {window.token} window frame {i}")
    for i, raw in enumerate(window.frames)
  )
  current = frames[h - 1]
  metadata = SceneMetadata(
    log_name=current.log_name,
    scene_token=current.scene_token,
    map_name=current.map_location,
    initial_token=current.token,
    num_history_frames=h,
    num_future_frames=scene_filter.num_future_frames,
  )
  return Scene(metadata, frames, sensor_root)


# ---------------------------------------------------------------------------------------------
# Stage-2 synthetic scenes


def _metadata_from_dict(raw: Any, path: Path) -> SceneMetadata:
  if not isinstance(raw, Mapping):
    raise LogFileError(f"synthetic scene {path}: 'scene_metadata' is not a dict: regenerate it")
  fields = {f.name for f in dataclasses.fields(SceneMetadata)}
  required = [f.name for f in dataclasses.fields(SceneMetadata) if f.default is dataclasses.MISSING]
  missing = [k for k in required if k not in raw]
  if missing:
    raise FrameFormatError(f"synthetic scene {path}: scene_metadata lacks {missing}: regenerate it")
  values = {k: raw[k] for k in fields if k in raw}
  for key in ("log_name", "scene_token", "map_name", "initial_token"):
    if not isinstance(values[key], str):
      raise FrameFormatError(f"synthetic scene {path}: scene_metadata.{key} is not a string")
  for key in ("num_history_frames", "num_future_frames"):
    if isinstance(values[key], bool) or not isinstance(values[key], int | np.integer):
      raise FrameFormatError(f"synthetic scene {path}: scene_metadata.{key} is not an integer")
    values[key] = int(values[key])
  for key in ("corresponding_original_scene", "corresponding_original_initial_token"):
    if values.get(key) is not None and not isinstance(values[key], str):
      raise FrameFormatError(f"synthetic scene {path}: scene_metadata.{key} is not a string")
  return SceneMetadata(**values)


def load_synthetic_scene_metadata(path: str | os.PathLike) -> SceneMetadata:
  """Reads only the metadata of a stage-2 scene pickle (what `filter_synthetic_scenes` needs)."""
  path = Path(path)
  data = load_pickle(path, what="synthetic scene")
  if not isinstance(data, Mapping) or "scene_metadata" not in data:
    raise LogFileError(
      f"synthetic scene {path} is not a NAVSIM scene pickle (no 'scene_metadata'): regenerate it"
    )
  return _metadata_from_dict(data["scene_metadata"], path)


def _extended_traffic_lights(raw: Any, path: Path) -> tuple[TrafficLights, ...] | None:
  if raw is None:
    return None
  if not isinstance(raw, list | tuple):
    raise FrameFormatError(
      f"synthetic scene {path}: extended_traffic_light_data is {type(raw).__name__}, expected a "
      "list with one entry per future step: regenerate it"
    )
  out = []
  for i, step in enumerate(raw):
    if isinstance(step, OpaqueObject):  # nuPlan TrafficLightStatuses(traffic_lights=[...])
      step = step.attribute("traffic_lights", [])
    out.append(parse_traffic_lights(step, where=f"synthetic scene {path} extended step {i}"))
  return tuple(out)


def load_synthetic_scene(path: str | os.PathLike, sensor_root: Path | None = None) -> Scene:
  """Reads a stage-2 scene pickle written by NAVSIM's `Scene.save_to_disk`.

  Args:
    path: `<two_stage>/synthetic_scene_pickles/<token>.pkl`.
    sensor_root: `<two_stage>/sensor_blobs`, where its images live.

  Returns:
    The scene (global poses, as stored).

  Raises:
    LogFileError: the file is missing, truncated or malformed.
  """
  path = Path(path)
  data = load_pickle(path, what="synthetic scene")
  if not isinstance(data, Mapping) or "scene_metadata" not in data or "frames" not in data:
    raise LogFileError(
      f"synthetic scene {path} is not a NAVSIM scene pickle (needs 'scene_metadata' and "
      "'frames'): regenerate it"
    )
  metadata = _metadata_from_dict(data["scene_metadata"], path)
  raw_frames = data["frames"]
  if not isinstance(raw_frames, list | tuple) or not raw_frames:
    raise LogFileError(f"synthetic scene {path}: 'frames' is not a non-empty list: regenerate it")
  if len(raw_frames) < metadata.num_history_frames:
    raise LogFileError(
      f"synthetic scene {path} has {len(raw_frames)} frames, fewer than its "
      f"num_history_frames={metadata.num_history_frames}: regenerate it"
    )
  frames = tuple(
    parse_synthetic_frame(
      raw,
      log_name=metadata.log_name,
      map_location=metadata.map_name,
      where=f"synthetic scene {path} frame {i}",
    )
    for i, raw in enumerate(raw_frames)
  )
  return Scene(
    metadata,
    frames,
    sensor_root,
    _extended_traffic_lights(data.get("extended_traffic_light_data"), path),
    data.get("extended_detections_tracks"),
  )


def filter_synthetic_scenes(
  scenes_dir: str | os.PathLike,
  scene_filter: SceneFilter,
  stage_one_final_frame_tokens: Iterable[str],
  report: FilterReport | None = None,
) -> dict[str, Path]:
  """Selects stage-2 scene pickles as NAVSIM's `filter_synthetic_scenes` does.

  A scene is kept if its initial token is in `synthetic_scene_tokens` (when given; then it is
  kept even without a stage-1 partner), else if its `corresponding_original_scene` is the final
  frame of a loaded stage-1 window; `log_names` applies in both cases.

  Args:
    scenes_dir: `<two_stage>/synthetic_scene_pickles`.
    scene_filter: the filter.
    stage_one_final_frame_tokens: final-frame tokens of the stage-1 windows.
    report: counts are added to it when given.

  Returns:
    Initial token -> pickle path, in file-name order.
  """
  scenes_dir = Path(scenes_dir)
  if not scenes_dir.is_dir():
    raise LogFileError(
      f"synthetic scene folder {scenes_dir} does not exist: download or generate the two-stage "
      "split's synthetic_scene_pickles"
    )
  finals = set(stage_one_final_frame_tokens)
  explicit = scene_filter.synthetic_scene_tokens
  explicit_set = None if explicit is None else set(explicit)
  logs = None if scene_filter.log_names is None else set(scene_filter.log_names)
  kept: dict[str, Path] = {}
  for path in sorted(scenes_dir.glob("*.pkl")):
    meta = load_synthetic_scene_metadata(path)
    if report is not None:
      report.synthetic_read += 1
    if explicit_set is not None and meta.initial_token not in explicit_set:
      continue
    if logs is not None and meta.log_name not in logs:
      continue
    if explicit_set is None and meta.corresponding_original_scene not in finals:
      continue
    kept[meta.initial_token] = path
  if report is not None:
    report.synthetic_kept += len(kept)
  return kept


class SceneLoader:
  """Scenes of one split: filtered stage-1 windows plus, for two-stage splits, stage-2 scenes.

  Frames are parsed when a scene is asked for, as NAVSIM does.
  """

  def __init__(
    self,
    *,
    log_dir: str | os.PathLike,
    scene_filter: SceneFilter,
    sensor_root: str | os.PathLike | None = None,
    synthetic_scenes_dir: str | os.PathLike | None = None,
    synthetic_sensor_root: str | os.PathLike | None = None,
  ):
    """Filters the scenes.

    Args:
      log_dir: `navsim_logs/<data_split>`.
      scene_filter: the filter.
      sensor_root: `sensor_blobs/<data_split>`, or None to load no sensors.
      synthetic_scenes_dir: `<two_stage>/synthetic_scene_pickles`; needed when the filter has
        `include_synthetic_scenes`.
      synthetic_sensor_root: `<two_stage>/sensor_blobs`.
    """
    self.scene_filter = scene_filter
    self.sensor_root = None if sensor_root is None else Path(sensor_root)
    self.synthetic_sensor_root = (
      None if synthetic_sensor_root is None else Path(synthetic_sensor_root)
    )
    self.windows, self.report = filter_scenes(log_dir, scene_filter)
    self.synthetic_paths: dict[str, Path] = {}
    if scene_filter.include_synthetic_scenes:
      if synthetic_scenes_dir is None:
        raise LogFileError(
          "the scene filter includes synthetic scenes but no synthetic_scene_pickles folder was "
          "given: pass synthetic_scenes_dir "
          "(OPENSCENE_DATA_ROOT/<two_stage>/synthetic_scene_pickles)"
        )
      finals = [w.final_frame_token for w in self.windows.values()]
      self.synthetic_paths = filter_synthetic_scenes(
        synthetic_scenes_dir, scene_filter, finals, self.report
      )

  @property
  def tokens_stage_one(self) -> list[str]:
    """Original (stage-1) scene tokens in load order."""
    return list(self.windows)

  @property
  def synthetic_tokens(self) -> list[str]:
    """Stage-2 scene tokens in load order."""
    return list(self.synthetic_paths)

  @property
  def tokens(self) -> list[str]:
    """All tokens: stage 1 then stage 2."""
    return self.tokens_stage_one + self.synthetic_tokens

  def _stage_two(self, listed: Sequence[str] | None) -> list[str] | None:
    if listed is None:
      return None
    wanted = set(listed)
    return [t for t in self.synthetic_paths if t in wanted]

  @property
  def reactive_tokens_stage_two(self) -> list[str] | None:
    """Loaded stage-2 tokens listed as reactive; None when the filter lists none."""
    return self._stage_two(self.scene_filter.reactive_synthetic_initial_tokens)

  @property
  def non_reactive_tokens_stage_two(self) -> list[str] | None:
    """Loaded stage-2 tokens listed as non-reactive; None when the filter lists none."""
    return self._stage_two(self.scene_filter.non_reactive_synthetic_initial_tokens)

  def __len__(self) -> int:
    return len(self.windows) + len(self.synthetic_paths)

  def __contains__(self, token: str) -> bool:
    return token in self.windows or token in self.synthetic_paths

  def get_scene(self, token: str) -> Scene:
    """The scene of `token` (stage 1 or stage 2).

    Raises:
      SceneTokenError: the token is not in this split.
    """
    if token in self.windows:
      return scene_from_window(self.windows[token], self.scene_filter, self.sensor_root)
    if token in self.synthetic_paths:
      return load_synthetic_scene(self.synthetic_paths[token], self.synthetic_sensor_root)
    raise SceneTokenError(
      f"token {token!r} is not a scene of this split ({len(self)} scenes; "
      f"{self.report.summary()}): check the split's token list and data folder"
    )

  def get_agent_input(self, token: str) -> AgentInput:
    """The planner input of `token`."""
    return self.get_scene(token).agent_input()

  def tokens_per_log(self) -> dict[str, list[str]]:
    """Log name -> its scene tokens (stage 1 by window, stage 2 by metadata)."""
    out: dict[str, list[str]] = {}
    for token, window in self.windows.items():
      log_name = window.frames[0].get("log_name", window.log_path.stem)
      out.setdefault(str(log_name), []).append(token)
    for token, path in self.synthetic_paths.items():
      out.setdefault(load_synthetic_scene_metadata(path).log_name, []).append(token)
    return out
