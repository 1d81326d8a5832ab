"""OpenScene log files and frame dicts: every key read, malformed frames and files named, fuzzed
bytes and dicts raising only our errors."""

from __future__ import annotations

import pickle

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from drivefuture_jax.data import logs
from drivefuture_jax.data.errors import FrameFormatError, LogFileError, NavsimDataError
from drivefuture_jax.data.logs import CAMERA_NAMES

from .conftest import ego_pose_at, make_frame, odd_values, token_of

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


@settings(max_examples=50, deadline=None)
@given(
  drop=st.sets(st.sampled_from(sorted(make_frame("l", 1, 0))), max_size=3),
  replace=st.dictionaries(st.sampled_from(sorted(make_frame("l", 1, 0))), odd_values, max_size=3),
  cam_replace=st.dictionaries(st.sampled_from(list(logs.CAMERA_KEYS)), odd_values, max_size=2),
  ann_replace=st.dictionaries(st.sampled_from(list(logs.ANNOTATION_KEYS)), odd_values, max_size=2),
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
