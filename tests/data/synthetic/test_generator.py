"""The generated world as a whole: NAVSIM's formats, determinism, two-stage integrity, and a
round trip through our own readers."""

from __future__ import annotations

import csv
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml
from pyogrio.raw import read as ogr_read

from drivefuture_jax.data import logs, maps, splits
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.synthetic import generator, traffic
from drivefuture_jax.data.synthetic.render import CAMERA_NAMES
from drivefuture_jax.data.synthetic.world import LOCATIONS, build_world
from tests.data.synthetic.world_files import FRAMES, SIZE, box_polygon, read_logs

REPO = Path(__file__).resolve().parents[3]
CHECKER = REPO.parent / "shared" / "tools" / "check_format.py"
CAMERA_KEYS = {
  "data_path",
  "sensor2lidar_rotation",
  "sensor2lidar_translation",
  "cam_intrinsic",
  "distortion",
}


def test_independent_format_checker_passes(world_root):
  if not CHECKER.is_file():
    pytest.skip(f"independent checker {CHECKER} is absent from this checkout")
  result = subprocess.run(
    [sys.executable, str(CHECKER), str(world_root)], capture_output=True, text=True, timeout=300
  )
  assert result.returncode == 0, result.stdout + result.stderr
  assert "0 problems" in result.stdout


def test_layout_and_frame_keys(world_root):
  osr = world_root / "openscene"
  for split in ("synthetic_train", "synthetic_test", "synthetic_hard"):
    assert len(list((osr / "navsim_logs" / split).glob("*.pkl"))) == 1
  frame = next(iter(read_logs(world_root).values()))[5]
  assert len(frame["token"]) == 16 and int(frame["token"], 16) >= 0
  assert frame["ego2global_rotation"].shape == (4,) and frame["can_bus"].shape == (18,)
  assert frame["anns"]["gt_boxes"].shape[1] == 7
  assert len(frame["anns"]["gt_names"]) == len(frame["anns"]["track_tokens"])
  assert frame["driving_command"].sum() == 1 and frame["lidar_path"].endswith(".pcd")
  assert all(isinstance(i, int) and isinstance(r, bool) for i, r in frame["traffic_lights"])
  maps = world_root / "maps"
  for loc in LOCATIONS:
    gpkg = maps / loc.name / loc.version / "map.gpkg"
    meta = ogr_read(gpkg, layer="meta")[3]
    assert list(meta[0]) == ["projectedCoordSystem"] and list(meta[1]) == [loc.crs]
    info, fids, _, cols = ogr_read(gpkg, layer="baseline_paths", return_fids=True)
    values = dict(zip(info["fields"], cols, strict=True))
    # Exactly one of lane_fid / lane_connector_fid is set; the other is -1, never NaN.
    assert np.all((values["lane_fid"] == -1) != (values["lane_connector_fid"] == -1))
    info, fids, _, cols = ogr_read(gpkg, layer="lanes_polygons", return_fids=True)
    assert np.array_equal(fids, dict(zip(info["fields"], cols, strict=True))["lane_fid"])
  for name in ("synthetic_train", "synthetic_test", "synthetic_hard_two_stage"):
    for folder in (world_root / "splits", osr / "splits"):
      sf = yaml.safe_load((folder / "scene_filter" / f"{name}.yaml").read_text())
      assert sf["num_history_frames"] == 4 and sf["log_names"]


def test_same_seed_same_bytes(tmp_path):
  plan = generator.plan_logs(1, 1)[1]
  a = generator.write_log(tmp_path / "a", 5, plan, FRAMES, SIZE, 1, 1)
  b = generator.write_log(tmp_path / "b", 5, plan, FRAMES, SIZE, 1, 1)
  assert a.tokens == b.tokens and a.groups == b.groups
  files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*.*"))
  files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*.*"))
  assert files_a == files_b and len(files_a) > 8 * FRAMES
  assert sum(rel.suffix == ".pcd" for rel in files_a) > FRAMES
  for rel in files_a:
    if rel.suffix in (".pkl", ".pcd") or rel.name.endswith("0.jpg"):
      assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
  c = generator.write_log(tmp_path / "c", 6, plan, FRAMES, SIZE, 1, 1)
  assert c.tokens != a.tokens


def test_two_stage_mapping_refers_to_existing_tokens(world_root):
  osr = world_root / "openscene"
  split = yaml.safe_load((world_root / "splits" / "synthetic_hard_two_stage.yaml").read_text())
  sf = yaml.safe_load(
    (world_root / "splits" / "scene_filter" / "synthetic_hard_two_stage.yaml").read_text()
  )
  assert split["data_split"] == "synthetic_hard" and sf["include_synthetic_scenes"]
  frames = next(
    iter(
      pickle.loads(p.read_bytes()) for p in (osr / "navsim_logs" / "synthetic_hard").glob("*.pkl")
    )
  )
  by_token = {f["token"]: (i, f) for i, f in enumerate(frames)}
  mapping = split["reactive_all_mapping"]
  assert mapping and set(sf["tokens"]) == {t for g in mapping for t in g[:2]}
  listed = set(sf["reactive_synthetic_initial_tokens"])
  rows = list(
    csv.DictReader((osr / "synthetic_hard_two_stage" / "synthetic_scenes_attributes.csv").open())
  )
  assert {r["token"] for r in rows} == listed
  for orig, prev, pairs in mapping:
    i, f_orig = by_token[orig]
    assert by_token[prev][0] == i - 1
    for now, before in pairs:
      assert {now, before} <= listed
      for token, initial, dt in ((now, orig, 4.0), (before, prev, 4.0)):
        assert len(token) == 17
        scene = pickle.loads(
          (
            osr / "synthetic_hard_two_stage" / "synthetic_scene_pickles" / f"{token}.pkl"
          ).read_bytes()
        )
        meta = scene["scene_metadata"]
        assert meta["scene_token"] == meta["initial_token"] == token
        assert meta["corresponding_original_initial_token"] == initial
        j, original = by_token[meta["corresponding_original_scene"]]
        assert original["timestamp"] - by_token[initial][1]["timestamp"] == int(dt * 1e6)
        current = scene["frames"][meta["num_history_frames"] - 1]
        assert current["token"] == token and current["timestamp"] == original["timestamp"]
        # Every frame, history and future, has all 8 cameras and its point cloud on disk.
        assert meta["num_future_frames"] == generator.STAGE2_FUTURE
        assert len(scene["frames"]) == meta["num_history_frames"] + meta["num_future_frames"]
        blobs = osr / "synthetic_hard_two_stage" / "sensor_blobs"
        for frame in scene["frames"]:
          assert sorted(frame["camera_dict"]) == sorted(c.lower() for c in CAMERA_NAMES)
          for cam in frame["camera_dict"].values():
            assert set(cam) == CAMERA_KEYS
            assert (blobs / cam["data_path"]).is_file()
          assert (blobs / frame["lidar_path"]).is_file()
        stamps = [f["timestamp"] for f in scene["frames"]]
        assert np.all(np.diff(stamps) == 500_000)
        # A plausible endpoint: near, not on, the original ego position 4 s later.
        shift = np.hypot(
          *(current["ego_status"]["ego_pose"][:2] - original["ego2global_translation"][:2])
        )
        assert shift < 3.5


def test_stage_two_scenes_are_complete_and_plausible(world_root):
  osr = world_root / "openscene"
  (log,) = (osr / "navsim_logs" / "synthetic_hard").glob("*.pkl")
  frames = pickle.loads(log.read_bytes())
  assert len(frames) == generator.hard_log_frames(2) > FRAMES
  split = yaml.safe_load((world_root / "splits" / "synthetic_hard_two_stage.yaml").read_text())
  stage_one = [t for group in split["reactive_all_mapping"] for t in group[:2]]
  assert len(split["reactive_all_mapping"]) == 2 and len(set(stage_one)) == len(stage_one)
  by_time = {f["timestamp"]: f for f in frames}
  scenes = list((osr / "synthetic_hard_two_stage" / "synthetic_scene_pickles").glob("*.pkl"))
  assert scenes
  drivable = {}
  ego_local = box_polygon(
    traffic.EGO_REAR_AXLE_TO_CENTER, 0.0, traffic.EGO_LENGTH, traffic.EGO_WIDTH, 0.0
  )
  for path in scenes:
    scene = pickle.loads(path.read_bytes())
    # NAVSIM's metric cache asks for the tracked objects of iterations 0..8 (4 s at 2 Hz).
    assert len(scene["frames"]) - scene["scene_metadata"]["num_history_frames"] >= 8
    # The perturbed future returns to the log: its last frame is the logged ego pose.
    last = scene["frames"][-1]
    logged = by_time[last["timestamp"]]["ego2global_translation"][:2]
    np.testing.assert_allclose(last["ego_status"]["ego_pose"][:2], logged, atol=1e-6)
    # A state a planner could reach: on the drivable area and inside no other road user.
    meta = scene["scene_metadata"]
    if meta["map_name"] not in drivable:
      w = build_world(next(loc for loc in LOCATIONS if loc.name == meta["map_name"]), 3)
      drivable[meta["map_name"]] = shapely.union_all(w.layers.layers["drivable_area"][0])
    for f in scene["frames"]:
      x, y, yaw = f["ego_status"]["ego_pose"]
      c, s = np.cos(yaw), np.sin(yaw)
      ego_box = box_polygon(
        x + c * traffic.EGO_REAR_AXLE_TO_CENTER,
        y + s * traffic.EGO_REAR_AXLE_TO_CENTER,
        traffic.EGO_LENGTH,
        traffic.EGO_WIDTH,
        yaw,
      )
      assert drivable[meta["map_name"]].contains(ego_box), (path.name, f["token"])
      for b in f["annotations"]["boxes"]:  # ego frame
        assert not ego_local.intersects(box_polygon(b[0], b[1], b[3], b[4], b[6])), path.name
    # The ego never drives backwards, and its recorded speed matches its displacement.
    poses = np.stack([f["ego_status"]["ego_pose"] for f in scene["frames"]])
    speeds = np.array([f["ego_status"]["ego_velocity"][0] for f in scene["frames"]])
    step = np.diff(poses[:, :2], axis=0)
    forward = np.cos(poses[:-1, 2]) * step[:, 0] + np.sin(poses[:-1, 2]) * step[:, 1]
    assert np.all(forward > -0.05) and np.all(speeds >= 0.0)
    mean_speed = np.linalg.norm(step, axis=1) / 0.5
    assert np.all(np.abs(mean_speed - 0.5 * (speeds[1:] + speeds[:-1])) < 1.5)


def test_round_trip_synthetic_world(tmp_path):
  generator = pytest.importorskip(
    "drivefuture_jax.data.synthetic.generator", reason="the synthetic world generator is absent"
  )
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
