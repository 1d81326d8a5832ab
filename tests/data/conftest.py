"""Hand-built OpenScene logs and a nuPlan map with known answers.

The map (`write_tiny_map`) is a straight road along +x:

```
 y=8  +------------------------------ walkway 43 ------------------------------+
 y=4  | lane 12 (index 0)  | connector-group 30 / intersection 40 | lane group 20 |
 y=0  | lane 11 (index 1)  | lane connector 31 (11 -> 21)         | lane 21       |
 y=-4 +--- lane group 10 --+------------- x=50..60 --------------+---- x=60..110
      carpark 44: x 0..20, y -20..-10; crosswalk 42: x 52..56, y -6..6; stop polygon 41
```

The log (`make_log_frames`) drives the ego along a curve, one frame every 0.5 s, with tokens
`f"{log_index:02x}{i:014x}"` and route ["10", "30", "20"] except at the frames in `no_route`.
Stage-two scenes on log_a (`synthetic_scene_dict`, `two_stage_root`) and the odd values fuzzed
frames and scenes are made of (`odd_values`) are shared by the log, scene and split tests.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
import shapely
from PIL import Image

from drivefuture_jax.data.logs import CAMERA_NAMES
from drivefuture_jax.data.paths import NavsimPaths

CRS = "EPSG:32619"


def _write_layer(path, layer, geometries, columns, geometry_type):
  from pyogrio.raw import write

  names = list(columns)
  values = [np.asarray(columns[n]) for n in names]
  write(
    path,
    shapely.to_wkb(np.asarray(geometries, dtype=object)),
    values,
    names,
    geometry_type=geometry_type,
    crs=CRS,
    layer=layer,
    driver="GPKG",
    append=Path(path).exists(),
  )


def write_tiny_map(path: Path, crs_meta: str = "epsg:32619", skip_layers: tuple = ()) -> Path:
  """Writes the map drawn in the module docstring to `path` (a map.gpkg)."""
  from pyogrio.raw import write

  box = shapely.box
  line = shapely.LineString
  layers = {
    "lane_groups_polygons": (
      [box(0, -4, 50, 4), box(60, -4, 110, 4)],
      {"fid": [10, 20]},
      "Polygon",
    ),
    "lane_group_connectors": (
      [box(50, -4, 60, 4)],
      {
        "fid": [30],
        "from_lane_group_fid": [10],
        "to_lane_group_fid": [20],
        "intersection_fid": [40],
      },
      "Polygon",
    ),
    "lanes_polygons": (
      [box(0, -4, 50, 0), box(0, 0, 50, 4), box(60, -4, 110, 0)],
      {
        "fid": [11, 12, 21],
        "lane_fid": [11, 12, 21],
        "lane_group_fid": [10, 10, 20],
        "lane_index": [1, 0, 0],
        "left_boundary_fid": [6, 7, 6],
        "right_boundary_fid": [5, 6, 5],
        "speed_limit_mps": [13.4, 13.4, 13.4],
      },
      "Polygon",
    ),
    "lane_connectors": (
      [line([(50, -2), (60, -2)])],
      {
        "fid": [31],
        "exit_lane_fid": [11],
        "entry_lane_fid": [21],
        "lane_group_connector_fid": [30],
        "speed_limit_mps": [8.0],
        "traffic_light_stop_line_fids": np.array(["41"], dtype=object),
      },
      "LineString",
    ),
    "gen_lane_connectors_scaled_width_polygons": (
      [box(50, -4, 60, 0)],
      {
        "fid": [32],
        "lane_connector_fid": [31],
        "left_boundary_fid": [6],
        "right_boundary_fid": [5],
      },
      "Polygon",
    ),
    "baseline_paths": (
      [
        line([(0, -2), (25, -2), (50, -2)]),
        line([(0, 2), (50, 2)]),
        line([(60, -2), (110, -2)]),
        line([(50, -2), (60, -2)]),
      ],
      {"fid": [1, 2, 3, 4], "lane_fid": [11, 12, 21, -1], "lane_connector_fid": [-1, -1, -1, 31]},
      "LineString",
    ),
    "boundaries": (
      [line([(0, -4), (110, -4)]), line([(0, 0), (110, 0)]), line([(0, 4), (110, 4)])],
      {"fid": [5, 6, 7]},
      "LineString",
    ),
    "intersections": ([box(50, -6, 60, 6)], {"fid": [40]}, "Polygon"),
    "stop_polygons": ([box(48, -4, 50, 0)], {"fid": [41], "stop_polygon_type_fid": [0]}, "Polygon"),
    "crosswalks": ([box(52, -6, 56, 6)], {"fid": [42]}, "Polygon"),
    "walkways": ([box(0, 6, 110, 8)], {"fid": [43]}, "Polygon"),
    "carpark_areas": ([box(0, -20, 20, -10)], {"fid": [44]}, "Polygon"),
  }
  path.parent.mkdir(parents=True, exist_ok=True)
  for name, (geometries, columns, kind) in layers.items():
    if name not in skip_layers:
      _write_layer(path, name, geometries, columns, kind)
  write(
    path,
    None,
    [np.array(["projectedCoordSystem"], dtype=object), np.array([crs_meta], dtype=object)],
    ["key", "value"],
    layer="meta",
    driver="GPKG",
    append=True,
  )
  return path


def write_maps_root(root: Path, location: str = "us-ma-boston", version: str = "9.12.1817"):
  """A NUPLAN_MAPS_ROOT with the tiny map at one location (the json lists only that one)."""
  write_tiny_map(root / location / version / "map.gpkg")
  (root / "nuplan-maps-v1.0.json").write_text(
    json.dumps({location: {"version": version, "layers": {}}})
  )
  return root


def ego_pose_at(i: int) -> np.ndarray:
  """Global pose (x, y, yaw) of frame i: a gentle left curve."""
  yaw = 0.3 + 0.05 * i
  return np.array([100.0 + 5.0 * i, -50.0 + 0.4 * i * i, yaw])


def yaw_quaternion(yaw: float) -> np.ndarray:
  return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def token_of(log_index: int, i: int) -> str:
  return f"{log_index:02x}{i:014x}"


def make_frame(log_name: str, log_index: int, i: int, *, route=("10", "30", "20")) -> dict:
  """One OpenScene frame dict holding every key NAVSIM reads."""
  x, y, yaw = ego_pose_at(i)
  token = token_of(log_index, i)
  cams = {}
  for k, name in enumerate(CAMERA_NAMES):
    cams[name] = {
      "data_path": f"{log_name}/{name}/{token}.jpg",
      "sensor2lidar_rotation": np.eye(3) * (1.0 + k),
      "sensor2lidar_translation": np.array([0.1 * k, 0.0, 1.5]),
      "cam_intrinsic": np.array([[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]]),
      "distortion": np.zeros(5),
    }
  n = i % 3
  return {
    "token": token,
    "frame_idx": i,
    "timestamp": 1_600_000_000_000_000 + 500_000 * i,
    "log_name": log_name,
    "log_token": f"log{log_index}",
    "scene_name": f"log-{log_index:04d}-scene",
    "scene_token": f"scene{log_index}",
    "map_location": "us-ma-boston",
    "vehicle_name": "veh-1",
    "roadblock_ids": list(route),
    "can_bus": np.zeros(18),
    "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
    "ego2global_translation": np.array([x, y, 0.2]),
    "ego2global_rotation": yaw_quaternion(yaw),
    "ego_dynamic_state": [5.0 + i, 0.1, 0.5, -0.05 * i],
    "traffic_lights": [(31, i % 2 == 0), (99, False)],
    "driving_command": np.array([0, 1, 0, 0]),
    "cams": cams,
    "sample_prev": None,
    "sample_next": None,
    "anns": {
      "gt_boxes": np.arange(n * 7, dtype=np.float64).reshape(n, 7),
      "gt_names": ["vehicle", "pedestrian", "barrier"][:n],
      "gt_velocity_3d": np.ones((n, 3)) * i,
      "instance_tokens": [f"inst{j}" for j in range(n)],
      "track_tokens": [f"track{j}" for j in range(n)],
    },
  }


def make_log_frames(log_name: str, log_index: int, num_frames: int, no_route=()) -> list[dict]:
  return [
    make_frame(log_name, log_index, i, route=() if i in no_route else ("10", "30", "20"))
    for i in range(num_frames)
  ]


def write_log(root: Path, data_split: str, log_name: str, frames: list[dict]) -> Path:
  path = root / "navsim_logs" / data_split / f"{log_name}.pkl"
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(pickle.dumps(frames))
  return path


def jpeg_bytes(color=(200, 30, 30), size=(32, 16)) -> bytes:
  buffer = io.BytesIO()
  Image.new("RGB", size, color).save(buffer, format="JPEG")
  return buffer.getvalue()


@pytest.fixture
def openscene_root(tmp_path) -> Path:
  """OPENSCENE_DATA_ROOT with two logs in split "mini": log_a (20 frames, frame 5 without route)
  and log_b (6 frames); CAM_F0 images of log_a frames 0..3."""
  root = tmp_path / "openscene"
  write_log(root, "mini", "log_a", make_log_frames("log_a", 1, 20, no_route=(5,)))
  write_log(root, "mini", "log_b", make_log_frames("log_b", 2, 6))
  for i in range(4):
    image = root / "sensor_blobs" / "mini" / "log_a" / "CAM_F0" / f"{token_of(1, i)}.jpg"
    image.parent.mkdir(parents=True, exist_ok=True)
    image.write_bytes(jpeg_bytes())
  return root


@pytest.fixture
def maps_root(tmp_path) -> Path:
  return write_maps_root(tmp_path / "maps")


@pytest.fixture
def paths(openscene_root, maps_root, tmp_path) -> NavsimPaths:
  return NavsimPaths(
    openscene_data_root=openscene_root,
    nuplan_maps_root=maps_root,
    navsim_exp_root=tmp_path / "exp",
  )


def synthetic_scene_dict(token, original_final_token, log_name="log_a", n=5):
  """A stage-two scene pickle's dict (NAVSIM's SyntheticSceneMetadata layout) on log_a."""
  frames = []
  for i in range(n):
    pose = ego_pose_at(10 + i)
    frames.append(
      {
        "token": token if i == 3 else f"{token[:-1]}{i}",
        "timestamp": 1_600_000_005_000_000 + 500_000 * i,
        "roadblock_ids": ["10", "30"],
        "traffic_lights": [(31, True)],
        "annotations": {
          "boxes": np.zeros((1, 7)),
          "names": ["vehicle"],
          "velocity_3d": np.zeros((1, 3)),
          "instance_tokens": ["i0"],
          "track_tokens": ["t0"],
        },
        "ego_status": {
          "ego_pose": pose,
          "ego_velocity": np.array([3.0, 0.0], dtype=np.float32),
          "ego_acceleration": np.zeros(2, dtype=np.float32),
          "driving_command": np.array([0, 1, 0, 0]),
          "in_global_frame": True,
        },
        "lidar_path": None,
        "camera_dict": {
          "cam_f0": {
            "data_path": Path(f"{log_name}/CAM_F0/{token}.jpg"),
            "sensor2lidar_rotation": np.eye(3),
            "sensor2lidar_translation": np.zeros(3),
            "cam_intrinsic": np.eye(3),
            "distortion": np.zeros(5),
          },
          **{name.lower(): {} for name in CAMERA_NAMES[1:]},
        },
      }
    )
  return {
    "scene_metadata": {
      "log_name": log_name,
      "scene_token": token,
      "map_name": "us-ma-boston",
      "initial_token": token,
      "num_history_frames": 4,
      "num_future_frames": 1,
      "corresponding_original_scene": original_final_token,
      "corresponding_original_initial_token": token_of(1, 3),
    },
    "frames": frames,
    "extended_traffic_light_data": [[(31, True)], [(31, False)]],
    "extended_detections_tracks": None,
  }


@pytest.fixture
def two_stage_root(openscene_root):
  """Three synthetic scenes: two ending on log_a's frames 11 and 12, one on no frame."""
  folder = openscene_root / "hard_two_stage" / "synthetic_scene_pickles"
  folder.mkdir(parents=True)
  # Stage 1 with 4 + 8 frames, interval 1: scene at frame 3 ends at frame 11.
  for token, final in (("a" * 17, token_of(1, 11)), ("b" * 17, token_of(1, 12)), ("c" * 17, "x")):
    (folder / f"{token}.pkl").write_bytes(pickle.dumps(synthetic_scene_dict(token, final)))
  return folder


# Values of every kind a fuzzed frame or scene field may take.
odd_values = st.one_of(
  st.none(),
  st.booleans(),
  st.integers(-5, 5),
  st.floats(allow_nan=True),
  st.text(max_size=5),
  st.lists(st.integers(0, 3), max_size=5),
  st.lists(st.floats(), max_size=8),
  st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
  st.just(np.zeros((2, 7))),
  st.just([(1, "red")]),
)
