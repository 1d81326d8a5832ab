"""Tests of the synthetic world: format, determinism, physical sanity, two-stage integrity."""

from __future__ import annotations

import csv
import pickle
import pickletools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml
from pyogrio.raw import read as ogr_read
from shapely.geometry import Polygon

from drivefuture_jax.data import pickles, sensors, synthetic
from drivefuture_jax.data.synthetic import generator, traffic
from drivefuture_jax.data.synthetic.render import CAMERA_NAMES
from drivefuture_jax.data.synthetic.world import GREEN, LOCATIONS, RED, YELLOW, build_world

REPO = Path(__file__).resolve().parents[2]
CHECKER = REPO.parent / "shared" / "tools" / "check_format.py"
SIZE = (160, 90)
FRAMES = 20
CAMERA_KEYS = {
  "data_path",
  "sensor2lidar_rotation",
  "sensor2lidar_translation",
  "cam_intrinsic",
  "distortion",
}


@pytest.fixture(scope="module")
def world_root(tmp_path_factory) -> Path:
  out = tmp_path_factory.mktemp("synthetic")
  summary = synthetic.generate(
    out,
    num_logs=2,
    seed=3,
    image_size=SIZE,
    frames_per_log=FRAMES,
    groups_per_log=2,
    pairs_per_group=2,
  )
  assert summary["logs"] == {"synthetic_train": 1, "synthetic_test": 1, "synthetic_hard": 1}
  return out


def _logs(root: Path) -> dict[str, list[dict]]:
  return {
    p.stem: pickle.loads(p.read_bytes())
    for p in sorted((root / "openscene" / "navsim_logs").glob("*/*.pkl"))
  }


def _box(x, y, length, width, yaw) -> Polygon:
  c, s = np.cos(yaw), np.sin(yaw)
  corners = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2)]
  corners.append((length / 2, -width / 2))
  return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in corners])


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
  frame = next(iter(_logs(world_root).values()))[5]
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


def test_ego_physically_sane(world_root):
  limit = max(e.speed_limit for loc in LOCATIONS for e in build_world(loc, 3).elements.values())
  ego = _box(traffic.EGO_REAR_AXLE_TO_CENTER, 0.0, traffic.EGO_LENGTH, traffic.EGO_WIDTH, 0.0)
  for name, frames in _logs(world_root).items():
    speeds = np.array([f["ego_dynamic_state"][0] for f in frames])
    assert np.all(speeds >= 0.0) and np.all(speeds <= limit + 1e-6), name
    xy = np.array([f["ego2global_translation"][:2] for f in frames])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(step <= limit * 0.5 + 0.1), name  # no teleporting between 2 Hz frames
    assert np.all(np.abs([f["ego_dynamic_state"][2] for f in frames]) <= 8.0 + 1e-6)
    for k, f in enumerate(frames):
      for b, n in zip(f["anns"]["gt_boxes"], f["anns"]["gt_names"], strict=True):
        if np.hypot(b[0], b[1]) < 12.0 and n in ("vehicle", "pedestrian"):
          assert not ego.intersects(_box(b[0], b[1], b[3], b[4], b[6])), (name, k, n)


def test_logged_ego_keeps_off_the_lane_centre_and_moves_nothing_else():
  # An ego exactly on its lane centre is collinear, to the last bit, with the agents on its lane
  # (real logs never are); the wobble moves the logged ego pose only, never the traffic.
  wobble = traffic.EgoWobble.draw(np.random.default_rng([3, 0, 3]))
  assert wobble == traffic.EgoWobble.draw(np.random.default_rng([3, 0, 3]))
  world = build_world(LOCATIONS[0], 3)
  base, moved = (
    traffic.simulate(world, np.random.default_rng(5), traffic.HARD, 20, 0.0, w)
    for w in (None, wobble)
  )
  a = np.array([f.ego for f in base.frames])
  b = np.array([f.ego for f in moved.frames])
  lateral = -np.sin(a[:, 2]) * (b[:, 0] - a[:, 0]) + np.cos(a[:, 2]) * (b[:, 1] - a[:, 1])
  along = np.cos(a[:, 2]) * (b[:, 0] - a[:, 0]) + np.sin(a[:, 2]) * (b[:, 1] - a[:, 1])
  np.testing.assert_allclose(along, 0.0, atol=1e-9)
  assert np.all(np.abs(lateral) >= 0.004 - 1e-9) and np.all(np.abs(lateral) <= 0.046 + 1e-9)
  assert len(set(np.sign(lateral))) == 1  # never crosses the centre
  turn = np.arctan2(np.sin(b[:, 2] - a[:, 2]), np.cos(b[:, 2] - a[:, 2]))
  assert 0.0 < np.abs(turn).max() < 0.005
  for f, g in zip(base.frames, moved.frames, strict=True):
    np.testing.assert_array_equal(f.boxes, g.boxes)
    np.testing.assert_array_equal(f.velocities, g.velocities)
    np.testing.assert_array_equal(f.lights, g.lights)
    assert f.ego_element == g.ego_element and abs(f.ego_speed - g.ego_speed) <= 0.01 * f.ego_speed
  # The heading is that of the offset path: along a straight centre, the chord direction.
  s = np.linspace(0.0, 200.0, 2001)
  path = np.array([wobble.shift((x, 0.0, 0.0), 0.0, x)[0] for x in s])
  chord = np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0]))
  np.testing.assert_allclose(chord, 0.5 * (path[1:, 2] + path[:-1, 2]), atol=1e-7)


def test_traffic_lights_cycle_and_logs_follow_the_schedule(world_root):
  world = build_world(LOCATIONS[0], 3)
  for plan in world.signals.values():
    for approach in plan.approaches:
      states = {plan.state(approach, t) for t in np.arange(0.0, plan.cycle, 0.5)}
      assert states == {GREEN, YELLOW, RED}
  # Light states recorded in the logs come from the schedule and both colours occur.
  seen = set()
  for frames in _logs(world_root).values():
    for f in frames:
      seen |= {r for _, r in f["traffic_lights"]}
  assert seen == {True, False}
  # Route connectors with a light change state within one cycle.
  frames = next(iter(_logs(world_root).values()))
  route_groups = {int(r) for r in frames[0]["roadblock_ids"]}
  for fid, e in world.elements.items():
    if e.has_light and e.group_fid in route_groups:
      cycle = world.signals[e.node].cycle
      assert len({world.light_state(fid, t) for t in np.arange(0, cycle, 0.5)}) == 3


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


def test_every_log_frame_has_its_point_cloud(world_root):
  osr = world_root / "openscene"
  for split in ("synthetic_train", "synthetic_test", "synthetic_hard"):
    for log in (osr / "navsim_logs" / split).glob("*.pkl"):
      frames = pickle.loads(log.read_bytes())
      for k, f in enumerate(frames):
        assert f["lidar_path"] == f"{f['log_name']}/MergedPointCloud/{f['token']}.pcd"
        np.testing.assert_array_equal(f["lidar2ego"], np.eye(4))
        if k % 7:
          continue
        points = sensors.load_lidar_pcd(osr / "sensor_blobs" / split / f["lidar_path"])
        assert points.shape[0] == 6 and 1000 < points.shape[1] < 5000, points.shape
        assert np.all(np.hypot(points[0], points[1]) < 85.0)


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
  ego_local = _box(traffic.EGO_REAR_AXLE_TO_CENTER, 0.0, traffic.EGO_LENGTH, traffic.EGO_WIDTH, 0.0)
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
      ego_box = _box(
        x + c * traffic.EGO_REAR_AXLE_TO_CENTER,
        y + s * traffic.EGO_REAR_AXLE_TO_CENTER,
        traffic.EGO_LENGTH,
        traffic.EGO_WIDTH,
        yaw,
      )
      assert drivable[meta["map_name"]].contains(ego_box), (path.name, f["token"])
      for b in f["annotations"]["boxes"]:  # ego frame
        assert not ego_local.intersects(_box(b[0], b[1], b[3], b[4], b[6])), path.name
    # The ego never drives backwards, and its recorded speed matches its displacement.
    poses = np.stack([f["ego_status"]["ego_pose"] for f in scene["frames"]])
    speeds = np.array([f["ego_status"]["ego_velocity"][0] for f in scene["frames"]])
    step = np.diff(poses[:, :2], axis=0)
    forward = np.cos(poses[:-1, 2]) * step[:, 0] + np.sin(poses[:-1, 2]) * step[:, 1]
    assert np.all(forward > -0.05) and np.all(speeds >= 0.0)
    mean_speed = np.linalg.norm(step, axis=1) / 0.5
    assert np.all(np.abs(mean_speed - 0.5 * (speeds[1:] + speeds[:-1])) < 1.5)


def test_pickles_name_numpy_core_so_numpy_1_loads_them(world_root):
  # NAVSIM pins numpy 1.23/1.24, which has no `numpy._core` (numpy 2's name for it).
  files = sorted((world_root / "openscene").rglob("*.pkl"))
  assert len(files) > 5
  for path in files[:: max(1, len(files) // 8)]:
    data = path.read_bytes()
    names = [arg for op, arg, _ in pickletools.genops(data) if "GLOBAL" in op.name]
    assert names and not [n for n in names if n.startswith("numpy._core")], path
  obj = {"a": np.arange(3.0), "s": np.float32(2.5), "u": np.array(["car"], dtype="<U16")}
  back = pickle.loads(pickles.numpy1_pickle(obj))
  np.testing.assert_array_equal(back["a"], obj["a"])
  assert back["s"] == np.float32(2.5) and back["u"].dtype == obj["u"].dtype
