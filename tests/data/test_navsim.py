"""Logs, scenes, SceneFilter windows, two-stage scenes and splits against hand-built data."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings

from drivefuture_jax.data import logs, scenes, sensors, splits
from drivefuture_jax.data.errors import (
  DataRootError,
  FrameFormatError,
  LogFileError,
  NavsimDataError,
  RouteError,
  SceneTokenError,
  SensorFileError,
  SplitError,
)
from drivefuture_jax.data.logs import CAMERA_NAMES
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.scenes import SceneFilter, SceneLoader, filter_scenes

from .conftest import ego_pose_at, make_frame, token_of

REPO = Path(__file__).resolve().parents[2]


def _pose_matrix(pose):
  c, s = np.cos(pose[2]), np.sin(pose[2])
  return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0, 0, 1.0]])


def _relative_by_matrices(origin, poses):
  inv = np.linalg.inv(_pose_matrix(origin))
  out = []
  for pose in poses:
    m = inv @ _pose_matrix(pose)
    out.append([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])])
  return np.array(out)


# --- quaternions -------------------------------------------------------------------------------


def test_quaternion_yaw_pure_rotations_and_pyquaternion_convention():
  for yaw in (-3.0, -1.0, 0.0, 0.4, 2.9):
    q = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    np.testing.assert_allclose(logs.quaternion_yaw(q), yaw, atol=1e-12)
  # Unnormalised input is normalised first; the yaw of a tilted quaternion follows pyquaternion's
  # yaw_pitch_roll: atan2(2 (wz - xy), |q|^2 - 2 (y^2 + z^2)) = atan2(2.24, 3.52), |q|^2 = 4.56.
  np.testing.assert_allclose(logs.quaternion_yaw([2.0, 0.2, 0.4, 0.6]), np.arctan2(2.24, 3.52))
  batch = logs.quaternion_yaw(np.array([[1.0, 0, 0, 0], [0, 0, 0, 1.0]]))
  np.testing.assert_allclose(batch, [0.0, np.pi])


# --- paths --------------------------------------------------------------------------------------


def test_paths_name_the_variable_when_unset_or_absent(tmp_path):
  empty = NavsimPaths.from_env({})
  with pytest.raises(DataRootError, match="OPENSCENE_DATA_ROOT is not set"):
    empty.navsim_logs("test")
  with pytest.raises(DataRootError, match="NUPLAN_MAPS_ROOT is not set"):
    empty.require_maps()
  with pytest.raises(DataRootError, match="NAVSIM_DEVKIT_ROOT"):
    NavsimPaths(navsim_devkit_root=tmp_path).require_devkit()
  absent = NavsimPaths.from_env({"OPENSCENE_DATA_ROOT": str(tmp_path / "nope")})
  with pytest.raises(DataRootError, match="is not a folder"):
    absent.require_openscene()


def test_paths_layout(paths, openscene_root):
  assert paths.navsim_logs("mini") == openscene_root / "navsim_logs" / "mini"
  assert paths.sensor_blobs("mini") == openscene_root / "sensor_blobs" / "mini"
  with pytest.raises(DataRootError, match="navsim_logs/trainval"):
    paths.navsim_logs("trainval")
  assert paths.metric_cache().parent.is_dir()
  assert paths.synthetic_sensor_blobs("navhard_two_stage") == (
    openscene_root / "navhard_two_stage" / "sensor_blobs"
  )


# --- log frames ---------------------------------------------------------------------------------


def test_load_log_reads_every_key(openscene_root):
  frames = logs.load_log(openscene_root / "navsim_logs" / "mini" / "log_a.pkl")
  assert len(frames) == 20
  f = frames[4]
  assert f.token == token_of(1, 4) and f.log_name == "log_a" and f.map_location == "us-ma-boston"
  assert f.timestamp == 1_600_000_000_000_000 + 2_000_000
  np.testing.assert_allclose(f.ego_pose, ego_pose_at(4), atol=1e-12)
  np.testing.assert_allclose(f.ego_velocity, [9.0, 0.1])
  np.testing.assert_allclose(f.ego_acceleration, [0.5, -0.2])
  assert f.ego_velocity.dtype == np.float32
  np.testing.assert_array_equal(f.driving_command, [0, 1, 0, 0])
  assert f.roadblock_ids == ("10", "30", "20")
  assert f.traffic_lights.lane_connector_ids.tolist() == ["31", "99"]
  assert f.traffic_lights.is_red.tolist() == [True, False]
  assert f.traffic_lights.red_ids() == ("31",)
  assert f.annotations.boxes.shape == (1, 7) and f.annotations.names.tolist() == ["vehicle"]
  assert f.annotations.track_tokens.tolist() == ["track0"]
  assert sorted(f.cameras) == sorted(CAMERA_NAMES)
  cam = f.cameras["CAM_L0"]
  np.testing.assert_allclose(cam.sensor2lidar_rotation, np.eye(3) * 2)
  np.testing.assert_allclose(cam.sensor2lidar_translation, [0.1, 0, 1.5])
  assert cam.intrinsics.shape == (3, 3) and cam.distortion.shape == (5,)
  assert cam.data_path == f"log_a/CAM_L0/{f.token}.jpg"
  assert f.lidar_path == f"log_a/MergedPointCloud/{f.token}.pcd"
  assert frames[0].annotations.boxes.shape == (0, 7)


def test_frame_without_annotations_is_hidden_test_data():
  raw = make_frame("log", 1, 0)
  del raw["anns"]
  assert logs.parse_frame(raw).annotations is None


@pytest.mark.parametrize(
  ("mutate", "message"),
  [
    (lambda f: f.pop("ego2global_rotation"), "'ego2global_rotation' is missing"),
    (lambda f: f.pop("token"), "'token' is missing"),
    (lambda f: f["cams"].pop("CAM_B0"), "lacks cameras"),
    (lambda f: f["cams"]["CAM_F0"].pop("cam_intrinsic"), "'cam_intrinsic' is missing"),
    (lambda f: f.update(ego_dynamic_state=[1.0, 2.0]), "shape"),
    (lambda f: f.update(ego2global_rotation=[0, 0, 0, 0]), "zero quaternion"),
    (lambda f: f.update(timestamp="late"), "integer"),
    (lambda f: f.update(traffic_lights=[(1, True, 3)]), "lane_connector_id, is_red"),
    (lambda f: f["anns"].update(gt_names=[]), "unequal lengths"),
  ],
)
def test_malformed_frame_names_file_and_key(mutate, message):
  raw = make_frame("log", 1, 1)
  mutate(raw)
  with pytest.raises(FrameFormatError, match=message) as info:
    logs.parse_frame(raw, where="log file x.pkl frame 1")
  assert "x.pkl frame 1" in str(info.value)


def test_missing_truncated_and_foreign_logs(tmp_path, openscene_root):
  with pytest.raises(LogFileError, match="does not exist"):
    logs.load_log(tmp_path / "absent.pkl")
  good = (openscene_root / "navsim_logs" / "mini" / "log_b.pkl").read_bytes()
  truncated = tmp_path / "truncated.pkl"
  truncated.write_bytes(good[: len(good) // 2])
  with pytest.raises(LogFileError, match="truncated"):
    logs.load_log(truncated)
  not_a_list = tmp_path / "dict.pkl"
  not_a_list.write_bytes(pickle.dumps({"token": "x"}))
  with pytest.raises(LogFileError, match="not a non-empty list"):
    logs.load_log(not_a_list)
  assert issubclass(LogFileError, NavsimDataError) and issubclass(NavsimDataError, ValueError)


def test_pickle_cannot_run_code(tmp_path):
  class Evil:
    def __reduce__(self):
      return (subprocess.call, (["touch", str(tmp_path / "pwned")],))

  path = tmp_path / "evil.pkl"
  path.write_bytes(pickle.dumps([Evil()]))
  with pytest.raises(LogFileError, match="refusing to load subprocess"):
    logs.load_log(path)
  assert not (tmp_path / "pwned").exists()

  class OpensFile:
    def __reduce__(self):
      return (np.memmap, (str(tmp_path / "made.bin"), np.uint8, "w+", 0, (8,)))

  path.write_bytes(pickle.dumps([OpensFile()]))
  with pytest.raises(LogFileError, match="refusing to load numpy"):
    logs.load_log(path)
  assert not (tmp_path / "made.bin").exists()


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


# --- SceneFilter windows ------------------------------------------------------------------------


def test_scene_filter_defaults_and_checks():
  f = SceneFilter()
  assert (f.num_history_frames, f.num_future_frames, f.frame_interval) == (4, 10, 14)
  assert f.has_route and f.max_scenes is None and f.tokens is None
  assert SceneFilter(tokens=["a", "b"]).tokens == ("a", "b")
  with pytest.raises(ValueError, match="num_history_frames"):
    SceneFilter(num_history_frames=0)
  with pytest.raises(ValueError, match="frame_interval"):
    SceneFilter(frame_interval=0)


def _tokens(log_dir, **kwargs):
  windows, report = filter_scenes(log_dir, SceneFilter(**kwargs))
  return list(windows), report


def test_windows_non_overlapping_by_default(paths):
  # log_a: 20 frames -> starts 0, 14 (short); log_b: 6 frames -> start 0 (short).
  tokens, report = _tokens(paths.navsim_logs("mini"))
  assert tokens == [token_of(1, 3)]
  assert (report.logs_read, report.windows, report.too_short, report.kept) == (2, 3, 2, 1)


def test_windows_with_interval_route_and_token_filters(paths):
  log_dir = paths.navsim_logs("mini")
  # frame_interval 1, 4 history + 4 future: log_a starts 0..12 are full (13), current = start+3;
  # frame 5 has no route -> start 2 dropped. log_b: 6 frames, all shorter than 8.
  tokens, report = _tokens(log_dir, num_future_frames=4, frame_interval=1)
  assert tokens == [token_of(1, s + 3) for s in range(13) if s != 2]
  assert (report.too_short, report.no_route, report.kept) == (7 + 6, 1, 12)
  tokens, _ = _tokens(log_dir, num_future_frames=4, frame_interval=1, has_route=False)
  assert token_of(1, 5) in tokens and len(tokens) == 13
  tokens, report = _tokens(
    log_dir, num_future_frames=4, frame_interval=3, tokens=[token_of(1, 6), token_of(1, 7), "zz"]
  )
  assert tokens == [token_of(1, 6)]  # starts 0, 3, 6, 9, 12 -> currents 3, 6, 9, 12, 15
  assert report.not_listed == 4 and report.missing_tokens == (token_of(1, 7), "zz")
  tokens, _ = _tokens(log_dir, num_history_frames=2, num_future_frames=1, max_scenes=3)
  assert tokens == [token_of(1, 1), token_of(1, 4), token_of(1, 7)]
  tokens, _ = _tokens(log_dir, num_history_frames=2, num_future_frames=1, log_names=["log_b"])
  assert tokens == [token_of(2, 1), token_of(2, 4)]


def test_scene_trajectories_and_agent_input(paths):
  sf = SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1)
  loader = SceneLoader(log_dir=paths.navsim_logs("mini"), scene_filter=sf)
  token = token_of(1, 6)
  scene = loader.get_scene(token)
  assert scene.token == token and not scene.is_synthetic and len(scene.frames) == 12
  assert scene.metadata.log_name == "log_a" and scene.metadata.map_name == "us-ma-boston"
  assert scene.metadata.scene_token == "scene1"
  future = scene.future_trajectory()
  assert future.shape == (8, 3)
  expected = _relative_by_matrices(ego_pose_at(6), [ego_pose_at(i) for i in range(7, 15)])
  np.testing.assert_allclose(future, expected, atol=1e-9)
  assert np.all(future[:, 0] > 0)  # the ego drives forward
  agent_input = scene.agent_input()
  assert agent_input.ego_poses.shape == (4, 3) and agent_input.ego_poses.dtype == np.float32
  np.testing.assert_allclose(agent_input.ego_poses[-1], 0.0, atol=1e-6)
  expected_hist = _relative_by_matrices(ego_pose_at(6), [ego_pose_at(i) for i in range(3, 7)])
  np.testing.assert_allclose(agent_input.ego_poses, expected_hist, atol=1e-5)
  np.testing.assert_allclose(agent_input.ego_velocities[:, 0], [8.0, 9.0, 10.0, 11.0])
  assert agent_input.driving_commands.shape == (4, 4)
  assert scene.require_route() == ("10", "30", "20")
  with pytest.raises(SceneTokenError, match="not a scene of this split"):
    loader.get_scene("ffffffffffffffff")
  assert loader.tokens_per_log() == {"log_a": loader.tokens_stage_one}


def test_scene_without_route_raises_route_error(paths):
  sf = SceneFilter(num_history_frames=1, num_future_frames=0, has_route=False)
  loader = SceneLoader(log_dir=paths.navsim_logs("mini"), scene_filter=sf)
  with pytest.raises(RouteError, match=token_of(1, 5)):
    loader.get_scene(token_of(1, 5)).require_route()


def test_bad_log_in_split_folder_names_the_file(paths, openscene_root):
  (openscene_root / "navsim_logs" / "mini" / "log_c.pkl").write_bytes(b"\x80\x04garbage")
  with pytest.raises(LogFileError, match="log_c.pkl"):
    filter_scenes(paths.navsim_logs("mini"), SceneFilter())
  with pytest.raises(LogFileError, match="does not exist"):
    filter_scenes(openscene_root / "navsim_logs" / "nope", SceneFilter())


# --- two-stage scenes ---------------------------------------------------------------------------


def _synthetic_scene_dict(token, original_final_token, log_name="log_a", n=5):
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
  folder = openscene_root / "hard_two_stage" / "synthetic_scene_pickles"
  folder.mkdir(parents=True)
  # Stage 1 with 4 + 8 frames, interval 1: scene at frame 3 ends at frame 11.
  for token, final in (("a" * 17, token_of(1, 11)), ("b" * 17, token_of(1, 12)), ("c" * 17, "x")):
    (folder / f"{token}.pkl").write_bytes(pickle.dumps(_synthetic_scene_dict(token, final)))
  return folder


def test_synthetic_scenes_link_through_final_frames(paths, two_stage_root):
  sf = SceneFilter(
    num_history_frames=4,
    num_future_frames=8,
    frame_interval=1,
    tokens=[token_of(1, 3)],
    include_synthetic_scenes=True,
  )
  loader = SceneLoader(
    log_dir=paths.navsim_logs("mini"), scene_filter=sf, synthetic_scenes_dir=two_stage_root
  )
  assert loader.tokens == [token_of(1, 3), "a" * 17]
  assert loader.report.synthetic_read == 3 and loader.report.synthetic_kept == 1
  scene = loader.get_scene("a" * 17)
  assert scene.is_synthetic and scene.metadata.corresponding_original_scene == token_of(1, 11)
  assert len(scene.frames) == 5 and set(scene.frames[0].cameras) == {"CAM_F0"}
  assert scene.frames[0].cameras["CAM_F0"].data_path == f"log_a/CAM_F0/{'a' * 17}.jpg"
  np.testing.assert_allclose(scene.agent_input().ego_poses[-1], 0.0, atol=1e-6)
  assert [tl.red_ids() for tl in scene.extended_traffic_lights] == [("31",), ()]
  explicit = SceneFilter(
    num_history_frames=4,
    num_future_frames=8,
    frame_interval=1,
    tokens=[token_of(1, 3)],
    include_synthetic_scenes=True,
    synthetic_scene_tokens=["c" * 17],
  )
  loader = SceneLoader(
    log_dir=paths.navsim_logs("mini"), scene_filter=explicit, synthetic_scenes_dir=two_stage_root
  )
  assert loader.synthetic_tokens == ["c" * 17]  # listed: kept without a stage-1 partner
  with pytest.raises(LogFileError, match="synthetic_scenes_dir"):
    SceneLoader(log_dir=paths.navsim_logs("mini"), scene_filter=explicit)


def test_synthetic_scene_with_nuplan_objects_loads_without_devkit(tmp_path):
  # A class from a module named nuplan.* stands in for TrafficLightStatusData/Status objects.
  module = type(sys)("nuplan.fake_tl")

  class TrafficLightStatusData:
    def __init__(self, status, lane_connector_id):
      self.status, self.lane_connector_id = status, lane_connector_id

  class TrafficLightStatuses:
    def __init__(self, lights):
      self.traffic_lights = lights

  for cls in (TrafficLightStatusData, TrafficLightStatuses):
    cls.__module__ = "nuplan.fake_tl"
    cls.__qualname__ = cls.__name__
    setattr(module, cls.__name__, cls)
  parent_missing = "nuplan" not in sys.modules
  if parent_missing:
    sys.modules["nuplan"] = type(sys)("nuplan")
  sys.modules["nuplan.fake_tl"] = module
  try:
    data = _synthetic_scene_dict("d" * 17, "x")
    data["extended_traffic_light_data"] = [
      TrafficLightStatuses([TrafficLightStatusData(2, 31), TrafficLightStatusData(0, 32)])
    ]
    path = tmp_path / f"{'d' * 17}.pkl"
    path.write_bytes(pickle.dumps(data))
  finally:
    del sys.modules["nuplan.fake_tl"]
    if parent_missing:
      del sys.modules["nuplan"]
  scene = scenes.load_synthetic_scene(path)
  assert scene.extended_traffic_lights[0].lane_connector_ids.tolist() == ["31", "32"]
  assert scene.extended_traffic_lights[0].red_ids() == ("31",)


def test_two_stage_mapping_integrity():
  raw = [[token_of(1, 3), token_of(1, 2), [["a" * 17, "b" * 17], ["c" * 17, "d" * 17]]]]
  mapping = splits.TwoStageMapping.from_raw(raw, "m")
  assert mapping.stage_one_tokens() == (token_of(1, 3), token_of(1, 2))
  assert mapping.stage_two_tokens() == tuple(t * 17 for t in "abcd")
  mapping.validate(SceneFilter(tokens=[token_of(1, 3), token_of(1, 2)]))
  with pytest.raises(SplitError, match="not in the filter's tokens"):
    mapping.validate(SceneFilter(tokens=[token_of(1, 3)]))
  with pytest.raises(SplitError, match="not in the filter's lists"):
    mapping.validate(SceneFilter(reactive_synthetic_initial_tokens=["a" * 17]))
  with pytest.raises(SplitError, match="appears twice"):
    splits.TwoStageMapping.from_raw(raw + raw, "m").validate()
  with pytest.raises(SplitError, match="not 17 chars"):
    splits.TwoStageMapping.from_raw([["x" * 16, "y" * 16, [["short", "b" * 17]]]], "m").validate()
  with pytest.raises(SplitError, match="entry 0"):
    splits.TwoStageMapping.from_raw([["x", "y"]], "m")


# --- splits -------------------------------------------------------------------------------------


def _fake_devkit(root: Path, name: str, data_split: str, sf: dict, mapping=None) -> Path:
  config = root / "navsim" / "planning" / "script" / "config" / "common" / "train_test_split"
  (config / "scene_filter").mkdir(parents=True, exist_ok=True)
  header = {"_target_": "navsim.common.dataclasses.SceneFilter", "_convert_": "all"}
  (config / "scene_filter" / f"{name}.yaml").write_text(yaml.safe_dump({**header, **sf}))
  tts = {"defaults": [{"scene_filter": name}], "data_split": data_split}
  if mapping is not None:
    tts["reactive_all_mapping"] = mapping
  (config / f"{name}.yaml").write_text(yaml.safe_dump(tts))
  return config


def test_our_split_file_with_inline_filter(tmp_path, paths):
  (tmp_path / "mine.yaml").write_text(
    "name: mine\ndata_split: mini\nscene_filter:\n  num_future_frames: 4\n  frame_interval: 2\n"
  )
  split = splits.resolve_split("mine", paths, splits_dir=tmp_path)
  assert split.data_split == "mini" and split.scene_filter.num_frames == 8
  assert split.scene_filter.frame_interval == 2 and split.two_stage_mapping is None
  loader = split.scene_loader(paths)
  assert loader.tokens[0] == token_of(1, 3)
  assert splits.resolve_split(tmp_path / "mine.yaml", paths).name == "mine"


def test_official_split_reads_navsim_checkout_and_mapping(tmp_path, paths, two_stage_root):
  devkit = tmp_path / "navsim_repo"
  mapping = [[token_of(1, 4), token_of(1, 3), [["a" * 17, "b" * 17]]]]
  sf = {
    "num_history_frames": 4,
    "num_future_frames": 8,
    "frame_interval": 1,
    "has_route": True,
    "max_scenes": None,
    "include_synthetic_scenes": True,
    "log_names": ["log_a"],
    "tokens": [token_of(1, 4), token_of(1, 3)],
    "reactive_synthetic_initial_tokens": ["a" * 17, "b" * 17],
  }
  config = _fake_devkit(devkit, "hard_two_stage", "mini", sf, mapping)
  ours = tmp_path / "ours"
  ours.mkdir()
  (ours / "hard.yaml").write_text(
    "name: hard\ndata_split: mini\nnavsim_split: hard_two_stage\ntwo_stage_folder: hard_two_stage\n"
  )
  devkit_paths = NavsimPaths(**{**paths.__dict__, "navsim_devkit_root": devkit})
  split = splits.resolve_split("hard", devkit_paths, splits_dir=ours)
  assert split.scene_filter.tokens == (token_of(1, 4), token_of(1, 3))
  assert split.two_stage_mapping.groups[0].synthetic_pairs == (("a" * 17, "b" * 17),)
  loader = split.scene_loader(devkit_paths)
  assert loader.tokens_stage_one == [token_of(1, 3), token_of(1, 4)]
  assert loader.synthetic_tokens == ["a" * 17, "b" * 17]
  assert loader.reactive_tokens_stage_two == ["a" * 17, "b" * 17]
  # NAVSIM's own files as paths or names.
  by_path = splits.resolve_split(config / "hard_two_stage.yaml", devkit_paths)
  assert by_path.data_split == "mini" and by_path.two_stage_folder == "hard_two_stage"
  by_filter = splits.resolve_split(config / "scene_filter" / "hard_two_stage.yaml", devkit_paths)
  assert by_filter.scene_filter == split.scene_filter
  by_name = splits.resolve_split("hard_two_stage", devkit_paths, splits_dir=ours)
  assert by_name.two_stage_mapping == split.two_stage_mapping


def test_split_errors(tmp_path, paths):
  with pytest.raises(SplitError, match="unknown split 'nope'.*NAVSIM_DEVKIT_ROOT"):
    splits.resolve_split("nope", paths, splits_dir=tmp_path)
  (tmp_path / "bad.yaml").write_text("data_split: mini\nscene_filter:\n  num_futur_frames: 3\n")
  with pytest.raises(SplitError, match="unknown scene filter keys"):
    splits.resolve_split("bad", paths, splits_dir=tmp_path)
  (tmp_path / "broken.yaml").write_text("data_split: [mini\n")
  with pytest.raises(SplitError, match="not valid YAML"):
    splits.resolve_split("broken", paths, splits_dir=tmp_path)
  (tmp_path / "official.yaml").write_text("data_split: test\nnavsim_split: navtest\n")
  with pytest.raises(DataRootError, match="NAVSIM_DEVKIT_ROOT is not set"):
    splits.resolve_split("official", paths, splits_dir=tmp_path)
  (tmp_path / "neg.yaml").write_text("data_split: mini\nscene_filter:\n  num_history_frames: 0\n")
  with pytest.raises(SplitError, match="num_history_frames"):
    splits.resolve_split("neg", paths, splits_dir=tmp_path)
  with pytest.raises(SplitError, match="does not exist"):
    splits.resolve_split(str(tmp_path / "absent.yaml"), paths)


@pytest.mark.parametrize("name", ["navtrain", "navtest", "navhard_two_stage", "warmup_two_stage"])
def test_repository_split_files_resolve_against_a_navsim_checkout(tmp_path, name):
  spec = yaml.safe_load((splits.SPLITS_DIR / f"{name}.yaml").read_text())
  two_stage = name.endswith("two_stage")
  sf = {
    "num_history_frames": 4,
    "num_future_frames": 8 if two_stage else 10,
    "frame_interval": 1,
    "tokens": ["0" * 16, "1" * 16],
    "include_synthetic_scenes": two_stage,
  }
  mapping = [["0" * 16, "1" * 16, [["2" * 17, "3" * 17]]]] if two_stage else None
  _fake_devkit(tmp_path, spec["navsim_split"], spec["data_split"], sf, mapping)
  split = splits.resolve_split(name, NavsimPaths(navsim_devkit_root=tmp_path))
  assert split.scene_filter.tokens == ("0" * 16, "1" * 16)
  assert split.data_split == {"navtrain": "trainval"}.get(name, "test")
  assert (split.two_stage_mapping is not None) == two_stage
  assert (split.two_stage_folder == name) if two_stage else split.two_stage_folder is None


@pytest.mark.parametrize("name", ["synthetic_train", "synthetic_test", "synthetic_hard_two_stage"])
def test_synthetic_split_files_parse(name):
  spec = yaml.safe_load((splits.SPLITS_DIR / f"{name}.yaml").read_text())
  assert spec["data_split"].startswith("synthetic_")
  assert set(spec) <= splits._OUR_KEYS


# --- fuzz ---------------------------------------------------------------------------------------


@settings(
  max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(max_size=400), cut=st.integers(0, 4000))
def test_fuzz_log_bytes_raise_only_our_errors(tmp_path, data, cut):
  good = pickle.dumps([make_frame("log", 1, 0)])
  for blob in (data, good[:cut], good[:cut] + data):
    path = tmp_path / "fuzz.pkl"
    path.write_bytes(blob)
    try:
      logs.load_log(path)
    except NavsimDataError:
      pass


_values = st.one_of(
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


@settings(max_examples=50, deadline=None)
@given(
  drop=st.sets(st.sampled_from(sorted(make_frame("l", 1, 0))), max_size=3),
  replace=st.dictionaries(st.sampled_from(sorted(make_frame("l", 1, 0))), _values, max_size=3),
  cam_replace=st.dictionaries(st.sampled_from(list(logs.CAMERA_KEYS)), _values, max_size=2),
  ann_replace=st.dictionaries(st.sampled_from(list(logs.ANNOTATION_KEYS)), _values, max_size=2),
)
def test_fuzz_frame_dicts_raise_only_frame_errors(drop, replace, cam_replace, ann_replace):
  raw = make_frame("log", 1, 2)
  for key in drop:
    raw.pop(key)
  raw.update(replace)
  if isinstance(raw.get("cams"), dict) and "CAM_F0" in raw["cams"]:
    raw["cams"]["CAM_F0"].update(cam_replace)
  if isinstance(raw.get("anns"), dict):
    raw["anns"].update(ann_replace)
  try:
    frame = logs.parse_frame(raw)
  except FrameFormatError:
    return
  assert frame.ego_pose.shape == (3,) and len(frame.cameras) == 8


@settings(
  max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
  meta=st.dictionaries(
    st.sampled_from(
      ["log_name", "initial_token", "num_history_frames", "map_name", "scene_token", "frames"]
    ),
    _values,
  )
)
def test_fuzz_synthetic_scene_pickles(tmp_path, meta):
  data = _synthetic_scene_dict("e" * 17, "x")
  frames = meta.pop("frames", data["frames"])
  data["scene_metadata"].update(meta)
  data["frames"] = frames
  path = tmp_path / "s.pkl"
  path.write_bytes(pickle.dumps(data))
  try:
    scenes.load_synthetic_scene(path)
  except NavsimDataError:
    pass


# --- round trip through the synthetic world -----------------------------------------------------


def test_round_trip_synthetic_world(tmp_path):
  generator = pytest.importorskip(
    "drivefuture_jax.data.synthetic.generator", reason="the synthetic world generator is absent"
  )
  from drivefuture_jax.data import maps

  out = tmp_path / "world"
  generator.generate(
    out,
    num_logs=2,
    seed=0,
    image_size=(96, 54),
    frames_per_log=20,
    num_hard_logs=1,
    groups_per_log=1,
    pairs_per_group=1,
  )
  paths = NavsimPaths(openscene_data_root=out / "openscene", nuplan_maps_root=out / "maps")
  maps.clear_map_cache()
  for name in ("synthetic_train", "synthetic_test"):
    loader = splits.resolve_split(name, paths).scene_loader(paths)
    assert len(loader) > 0, loader.report.summary()
    token = loader.tokens[len(loader) // 2]
    scene = loader.get_scene(token)
    raw = logs.load_log_dicts(loader.windows[token].log_path)
    current = next(f for f in raw if f["token"] == token)
    np.testing.assert_allclose(
      scene.current_frame.ego_pose[:2], np.asarray(current["ego2global_translation"])[:2]
    )
    assert scene.current_frame.roadblock_ids == tuple(str(r) for r in current["roadblock_ids"])
    assert scene.future_trajectory().shape == (10, 3)
    assert scene.load_image(3, "CAM_F0").ndim == 3
    nuplan_map = maps.get_map(scene.metadata.map_name, paths.nuplan_maps_root)
    route = nuplan_map.route_lanes(scene.require_route())
    assert route.all_lane_ids() or route.all_lane_connector_ids()
    assert nuplan_map.in_drivable_area(scene.current_frame.ego_pose[None, :2])[0]
  hard = splits.resolve_split("synthetic_hard_two_stage", paths)
  loader = hard.scene_loader(paths)
  assert hard.two_stage_mapping is not None and loader.synthetic_tokens
  hard.two_stage_mapping.validate(hard.scene_filter)
  assert set(hard.two_stage_mapping.stage_one_tokens()) <= set(loader.tokens_stage_one)
  assert set(hard.two_stage_mapping.stage_two_tokens()) <= set(loader.synthetic_tokens)
  assert all(loader.get_scene(t).is_synthetic for t in loader.synthetic_tokens[:3])
