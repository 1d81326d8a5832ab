"""SceneFilter windows, scenes and their trajectories, and two-stage (synthetic) scenes against
hand-built logs."""

from __future__ import annotations

import pickle
import sys

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from drivefuture_jax.data import scenes
from drivefuture_jax.data.errors import (
  LogFileError,
  NavsimDataError,
  RouteError,
  SceneTokenError,
)
from drivefuture_jax.data.scenes import SceneFilter, SceneLoader, filter_scenes

from .conftest import ego_pose_at, odd_values, synthetic_scene_dict, token_of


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
    data = synthetic_scene_dict("d" * 17, "x")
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


@settings(
  max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
  meta=st.dictionaries(
    st.sampled_from(
      ["log_name", "initial_token", "num_history_frames", "map_name", "scene_token", "frames"]
    ),
    odd_values,
  )
)
def test_fuzz_synthetic_scene_pickles(tmp_path, meta):
  data = synthetic_scene_dict("e" * 17, "x")
  frames = meta.pop("frames", data["frames"])
  data["scene_metadata"].update(meta)
  data["frames"] = frames
  path = tmp_path / "s.pkl"
  path.write_bytes(pickle.dumps(data))
  try:
    scenes.load_synthetic_scene(path)
  except NavsimDataError:
    pass
