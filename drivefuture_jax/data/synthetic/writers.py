"""Writers of the synthetic world in the real on-disk formats.

* nuPlan maps: `nuplan-maps-v1.0.json` and `<location>/<version>/map.gpkg` with a `meta` table
  (projected CRS) and the vector layers NAVSIM's map API reads, fids as the object ids.
* OpenScene log pickles: a list of frame dicts with every key of navsim-spec section 1.2.
* NAVSIM stage-2 scene pickles (`Scene.save_to_disk` layout) and split YAML files in NAVSIM's
  `train_test_split` / `scene_filter` format.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import shapely
from pyogrio.raw import write as ogr_write

from drivefuture_jax.data.pickles import numpy1_pickle
from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic.render import CAMERA_NAMES, Camera
from drivefuture_jax.data.synthetic.world import RED, World
from drivefuture_jax.geometry import principal_value

MAP_VERSION = "nuplan-maps-v1.0"
LIDAR_FOLDER = "MergedPointCloud"
ANNOTATION_RADIUS_M = 80.0
DETECTION_NOISE = np.array([0.02, 0.02, 0.003])
"""Standard deviation of the logged boxes' x, y (m) and heading (rad) around the true state."""
TRAFFIC_LIGHT_RADIUS_M = 100.0


def write_maps(worlds: list[World], maps_root: Path) -> list[Path]:
  """Writes the map version JSON and one GPKG per location.

  Args:
    worlds: one world per nuPlan location.
    maps_root: `$NUPLAN_MAPS_ROOT`.

  Returns:
    The GPKG paths written.
  """
  maps_root.mkdir(parents=True, exist_ok=True)
  meta = {w.location.name: {"version": w.location.version, "layers": {}} for w in worlds}
  (maps_root / f"{MAP_VERSION}.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
  paths = []
  for w in worlds:
    path = maps_root / w.location.name / w.location.version / "map.gpkg"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
      path.unlink()
    ogr_write(
      str(path),
      None,
      [np.array(["projectedCoordSystem"], dtype=object), np.array([w.location.crs], dtype=object)],
      fields=["key", "value"],
      layer="meta",
      driver="GPKG",
      geometry_type=None,
    )
    for name in sorted(w.layers.layers):
      geoms, cols, gtype = w.layers.layers[name]
      if gtype == "Unknown":
        geoms = [g if g.geom_type == "MultiPolygon" else shapely.MultiPolygon([g]) for g in geoms]
        gtype = "MultiPolygon"
      names = list(cols)
      data = []
      for k in names:
        values = cols[k]
        if isinstance(values[0], str):
          data.append(np.array(values, dtype=object))
        elif isinstance(values[0], float):
          data.append(np.array(values, dtype=np.float64))
        else:
          data.append(np.array(values, dtype=np.int64))
      ogr_write(
        str(path),
        shapely.to_wkb(np.array(geoms, dtype=object)),
        data,
        fields=names,
        layer=name,
        driver="GPKG",
        crs=w.location.crs,
        geometry_type=gtype,
      )
    paths.append(path)
  return paths


def _se3(translation, rotation: np.ndarray) -> np.ndarray:
  m = np.eye(4)
  m[:3, :3] = rotation
  m[:3, 3] = translation
  return m


def camera_dict(cams: list[Camera], log_name: str, token: str, *, lower: bool = False) -> dict:
  """The `cams` entry of a frame: calibration of the 8 cameras and their image paths.

  Args:
    cams: the cameras.
    log_name: the log (first path component, as OpenScene).
    token: frame token (the image file name).
    lower: NAVSIM's stage-2 pickles use lower-case keys (`cam_f0`).

  Returns:
    Camera name -> {data_path, sensor2lidar_rotation, sensor2lidar_translation, cam_intrinsic,
    distortion}.
  """
  out = {}
  for cam in cams:
    out[cam.name.lower() if lower else cam.name] = {
      "data_path": f"{log_name}/{cam.name}/{token}.jpg",
      "sensor2lidar_rotation": cam.rotation.copy(),
      "sensor2lidar_translation": cam.translation.copy(),
      "cam_intrinsic": cam.intrinsic.copy(),
      "distortion": np.zeros(5),
    }
  return out


def lidar_path(log_name: str, token: str) -> str:
  """`lidar_path` of a frame, relative to the sensor-blob folder (OpenScene's layout).

  Args:
    log_name: the log (first path component).
    token: frame token (the file name).

  Returns:
    `<log>/MergedPointCloud/<token>.pcd`.
  """
  return f"{log_name}/{LIDAR_FOLDER}/{token}.pcd"


def annotations_in_ego_frame(state, ego_pose, rng: np.random.Generator) -> dict:
  """Object boxes of a frame state, within ANNOTATION_RADIUS_M, in the frame of `ego_pose`.

  Args:
    state: a traffic FrameState (global boxes).
    ego_pose: (x, y, yaw) of the ego rear axle.
    rng: generator for the detection noise and the per-box instance tokens.

  Returns:
    OpenScene `anns` dict.
  """
  x, y, yaw = ego_pose
  boxes = state.boxes
  d = boxes[:, :2] - (x, y)
  keep = np.nonzero(np.hypot(d[:, 0], d[:, 1]) < ANNOTATION_RADIUS_M)[0]
  rot = geo.rotz(-yaw)[:2, :2]
  local = boxes[keep].copy()
  local[:, :2] = d[keep] @ rot.T
  local[:, 6] = principal_value(local[:, 6] - yaw)
  # Detection noise, as a perception stack's boxes jitter: without it every agent sits exactly
  # on a lane centre, collinear with the ego to the last bit, a case real logs never show.
  jitter = rng.normal(size=(len(keep), 3)) * DETECTION_NOISE
  local[:, :2] += jitter[:, :2]
  local[:, 6] = principal_value(local[:, 6] + jitter[:, 2])
  vel = np.zeros((len(keep), 3))
  vel[:, :2] = state.velocities[keep] @ rot.T
  return {
    "gt_boxes": local.astype(np.float32),
    "gt_names": np.array(state.names[keep], dtype="<U16"),
    "gt_velocity_3d": vel.astype(np.float32),
    "instance_tokens": [rng.bytes(8).hex() for _ in keep],
    "track_tokens": [str(t) for t in state.tracks[keep]],
  }


def traffic_lights_near(world: World, state, ego_pose) -> list:
  """`traffic_lights` of a frame: (lane connector id, is_red) of lights near the ego.

  Args:
    world: the road network.
    state: a traffic FrameState.
    ego_pose: (x, y, yaw).

  Returns:
    A list of (int, bool).
  """
  out = []
  for fid, st in state.lights:
    p = world.elements[int(fid)].centerline[0]
    if np.hypot(p[0] - ego_pose[0], p[1] - ego_pose[1]) < TRAFFIC_LIGHT_RADIUS_M:
      out.append((int(fid), bool(st == RED)))
  return out


def openscene_frame(
  *,
  world: World,
  cams: list[Camera],
  state,
  ego_pose,
  token: str,
  frame_idx: int,
  timestamp: int,
  log_name: str,
  log_token: str,
  scene_name: str,
  scene_token: str,
  roadblock_ids: list,
  rng: np.random.Generator,
) -> dict:
  """One OpenScene frame dict (navsim-spec 1.2) for an ego pose in a traffic state.

  Args:
    world: the road network.
    cams: the cameras.
    state: the traffic FrameState at this time.
    ego_pose: (x, y, yaw) of the ego rear axle (the state's, or a perturbed one).
    token: frame token.
    frame_idx: index of the frame in its log.
    timestamp: microseconds.
    log_name: log name.
    log_token: log token.
    scene_name: nuPlan-style scene name.
    scene_token: nuPlan scene token.
    roadblock_ids: route lane group / lane group connector ids.
    rng: generator for instance tokens.

  Returns:
    The frame dict (sample_prev / sample_next are filled in by the caller).
  """
  x, y, yaw = ego_pose
  quat = geo.yaw_to_quaternion(yaw)
  ax, ay = state.ego_accel
  ego2global = _se3([x, y, 0.0], geo.rotz(yaw))
  can_bus = np.zeros(18)
  can_bus[:3] = (x, y, 0.0)
  can_bus[3:7] = quat
  can_bus[7:10] = (ax, ay, 0.0)
  can_bus[10:13] = (state.ego_speed, 0.0, 0.0)
  can_bus[13:16] = (0.0, 0.0, state.ego_yaw_rate)
  return {
    "token": token,
    "frame_idx": frame_idx,
    "timestamp": int(timestamp),
    "log_name": log_name,
    "log_token": log_token,
    "scene_name": scene_name,
    "scene_token": scene_token,
    "map_location": world.location.name,
    "vehicle_name": "synthetic-ego",
    "roadblock_ids": [str(r) for r in roadblock_ids],
    "can_bus": can_bus,
    "lidar_path": lidar_path(log_name, token),
    "lidar2ego_translation": np.zeros(3),
    "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
    "ego2global_translation": np.array([x, y, 0.0]),
    "ego2global_rotation": quat,
    "ego2global": ego2global,
    "lidar2ego": np.eye(4),
    "lidar2global": ego2global.copy(),
    "ego_dynamic_state": [float(state.ego_speed), 0.0, float(ax), float(ay)],
    "traffic_lights": traffic_lights_near(world, state, ego_pose),
    "driving_command": state.command.copy(),
    "cams": camera_dict(cams, log_name, token),
    "sample_prev": None,
    "sample_next": None,
    "anns": annotations_in_ego_frame(state, ego_pose, rng),
  }


def write_pickle(path: Path, obj) -> None:
  """Pickles `obj` to `path` so that numpy 1 and 2 read it (`pickles.numpy1_pickle`).

  Written atomically: a partial file never has the final name.
  """
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_bytes(numpy1_pickle(obj))
  os.replace(tmp, path)


def _yaml_scalar(v) -> str:
  if v is None:
    return "null"
  if isinstance(v, bool):
    return "true" if v else "false"
  if isinstance(v, int | float):
    return repr(v)
  return "'" + str(v).replace("'", "''") + "'"


def _yaml_list(items, indent: int) -> list[str]:
  pad = " " * indent
  lines = []
  for it in items:
    if isinstance(it, list | tuple):
      sub = _yaml_list(it, indent + 2)
      lines.append(pad + "- " + sub[0].lstrip())
      lines.extend(sub[1:])
    else:
      lines.append(f"{pad}- {_yaml_scalar(it)}")
  if not items:
    lines.append(pad + "[]")
  return lines


def yaml_text(mapping: dict) -> str:
  """A YAML document of a flat mapping of scalars and (nested) lists, NAVSIM's config style.

  Args:
    mapping: key -> scalar, list (of scalars or nested lists) or None.

  Returns:
    The YAML text.
  """
  lines = []
  for k, v in mapping.items():
    if isinstance(v, list | tuple):
      if not v:
        lines.append(f"{k}: []")
        continue
      lines.append(f"{k}:")
      lines.extend(_yaml_list(v, 0))
    else:
      lines.append(f"{k}: {_yaml_scalar(v)}")
  return "\n".join(lines) + "\n"


def write_split(
  splits_dir: Path,
  name: str,
  data_split: str,
  *,
  num_future_frames: int,
  log_names: list,
  tokens: list | None = None,
  synthetic_tokens: list | None = None,
  mapping: list | None = None,
) -> None:
  """Writes `<name>.yaml` (train_test_split) and `scene_filter/<name>.yaml` as NAVSIM lays out.

  Args:
    splits_dir: the folder laid out as NAVSIM's `train_test_split` config folder.
    name: split name.
    data_split: folder under navsim_logs/ and sensor_blobs/.
    num_future_frames: SceneFilter.num_future_frames.
    log_names: logs of the split.
    tokens: stage-1 tokens, or None for all.
    synthetic_tokens: stage-2 initial tokens (two-stage splits).
    mapping: `reactive_all_mapping` groups (two-stage splits).
  """
  scene_filter = {
    "_target_": "navsim.common.dataclasses.SceneFilter",
    "_convert_": "all",
    "num_history_frames": 4,
    "num_future_frames": num_future_frames,
    "frame_interval": 1,
    "has_route": True,
    "max_scenes": None,
  }
  if synthetic_tokens is not None:
    scene_filter["include_synthetic_scenes"] = True
  scene_filter["log_names"] = sorted(log_names)
  scene_filter["tokens"] = sorted(tokens) if tokens is not None else None
  if synthetic_tokens is not None:
    scene_filter["reactive_synthetic_initial_tokens"] = sorted(synthetic_tokens)
  (splits_dir / "scene_filter").mkdir(parents=True, exist_ok=True)
  (splits_dir / "scene_filter" / f"{name}.yaml").write_text(yaml_text(scene_filter))
  head = f"defaults:\n- scene_filter: {name}\n"
  body = {"data_split": data_split}
  if mapping is not None:
    body["reactive_all_mapping"] = mapping
  (splits_dir / f"{name}.yaml").write_text(head + yaml_text(body))


__all__ = [
  "CAMERA_NAMES",
  "LIDAR_FOLDER",
  "MAP_VERSION",
  "annotations_in_ego_frame",
  "camera_dict",
  "lidar_path",
  "openscene_frame",
  "traffic_lights_near",
  "write_maps",
  "write_pickle",
  "write_split",
  "yaml_text",
]
