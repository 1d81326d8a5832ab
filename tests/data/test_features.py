"""Features and targets on hand-built scenes with known answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from drivefuture_jax.data import features as F
from drivefuture_jax.data import maps
from drivefuture_jax.data.errors import SensorFileError
from drivefuture_jax.data.logs import Annotations, parse_frame
from drivefuture_jax.data.scenes import Scene, SceneMetadata
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config

from .conftest import make_frame, write_maps_root

ROOT = Path(__file__).resolve().parents[2]
CURRENT = 3  # index of the current frame (4 history frames)
CAMERA_COLORS = {
  "CAM_L0": (220, 40, 40),
  "CAM_F0": (40, 220, 40),
  "CAM_R0": (40, 40, 220),
  "CAM_L2": (220, 220, 40),
  "CAM_B0": (40, 220, 220),
  "CAM_R2": (220, 40, 220),
}
IMAGE_WH = (192, 108)


def local_pose(k: int) -> np.ndarray:
  """Pose of frame CURRENT + k in the current frame: a gentle left curve."""
  return np.array([2.0 * k, 0.1 * k * k, 0.05 * k])


def compose(origin, local) -> np.ndarray:
  c, s = np.cos(origin[2]), np.sin(origin[2])
  return np.array(
    [
      origin[0] + c * local[0] - s * local[1],
      origin[1] + s * local[0] + c * local[1],
      origin[2] + local[2],
    ]
  )


def hand_scene(
  root: Path,
  *,
  origin=(30.0, 0.0, 0.0),
  num_frames: int = 14,
  boxes=(),
  names=(),
  image_frames=(CURRENT - 1, CURRENT, CURRENT + 3),
  missing=(),
  lights=(),
) -> Scene:
  """A scene of `num_frames` frames (4 history) on the tiny map, images on disk.

  Args:
    root: folder for the sensor blobs.
    origin: global (x, y, yaw) of the current frame.
    num_frames: frames of the scene (fewer than 4 + 8 cuts the future, as at a log's end).
    boxes: (N, 7) boxes of the current frame in its ego frame.
    names: their class names.
    image_frames: frames whose 6 panorama images are written.
    missing: (frame, camera) images not written.
    lights: (lane connector id, is_red) of every frame's traffic lights.
  """
  sensor_root = root / "sensors"
  frames = []
  for i in range(num_frames):
    raw = make_frame("log_h", 7, i)
    pose = compose(origin, local_pose(i - CURRENT))
    raw["ego2global_translation"] = np.array([pose[0], pose[1], 0.0])
    raw["ego2global_rotation"] = np.array([np.cos(pose[2] / 2), 0, 0, np.sin(pose[2] / 2)])
    raw["ego_dynamic_state"] = [5.0, 0.5, 1.0, -0.2]
    raw["driving_command"] = np.array([0, 0, 1, 0])
    raw["traffic_lights"] = [(c, red) for c, red in lights]
    n = len(boxes)
    raw["anns"] = {
      "gt_boxes": np.asarray(boxes, np.float64).reshape(n, 7),
      "gt_names": list(names),
      "gt_velocity_3d": np.zeros((n, 3)),
      "instance_tokens": [f"i{j}" for j in range(n)],
      "track_tokens": [f"t{j}" for j in range(n)],
    }
    frames.append(parse_frame(raw, where=f"hand frame {i}"))
    if i in image_frames:
      for cam, color in CAMERA_COLORS.items():
        if (i, cam) in missing:
          continue
        path = sensor_root / frames[-1].cameras[cam].data_path
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", IMAGE_WH, color).save(path, format="JPEG", quality=95)
  metadata = SceneMetadata(
    log_name="log_h",
    scene_token="scene7",
    map_name="us-ma-boston",
    initial_token=frames[CURRENT].token,
    num_history_frames=CURRENT + 1,
    num_future_frames=num_frames - CURRENT - 1,
  )
  return Scene(metadata, tuple(frames), sensor_root)


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory):
  root = write_maps_root(tmp_path_factory.mktemp("maps"))
  maps.clear_map_cache()
  return maps.get_map("us-ma-boston", root)


def cell(x: float, y: float, settings: F.FeatureSettings) -> tuple[int, int]:
  """BEV (row, column) holding ego-frame point (x, y)."""
  p = settings.bev_pixel_size
  return int(np.floor(x / p)), int(np.floor(y / p)) + settings.bev_size[1] // 2


# ---------------------------------------------------------------------------------------------
# Cameras


def test_crop_box_is_transfusers_at_1920x1080():
  s = F.FeatureSettings()
  assert F.crop_box(1920, 1080, "CAM_L0", s) == (416, 28, 1504, 1052)
  assert F.crop_box(1920, 1080, "CAM_R2", s) == (416, 28, 1504, 1052)
  assert F.crop_box(1920, 1080, "CAM_F0", s) == (0, 28, 1920, 1052)
  assert F.crop_box(1920, 1080, "CAM_B0", s) == (0, 28, 1920, 1052)
  widths = [F.crop_box(1920, 1080, c, s) for c in F.FRONT_CAMERAS]
  assert sum(r - left for left, _, r, _ in widths) == 4096  # 1088 + 1920 + 1088, 4:1 at 1024
  # Fractions: half-size images are cut at half the pixels.
  assert F.crop_box(960, 540, "CAM_L0", s) == (208, 14, 752, 526)


def test_stitch_puts_known_pixels_in_place():
  h, w = 135, 240
  rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  images = [np.stack([rows, cols, np.full_like(rows, k)], -1).astype(np.uint8) for k in range(3)]
  top, side = round(h * 28 / 1080), round(w * 416 / 1920)  # 4 and 52
  out_h, out_w = h - 2 * top, 2 * (w - 2 * side) + w
  s = F.FeatureSettings(image_size=(out_h, out_w))
  pano = F.stitch_panorama(images, F.FRONT_CAMERAS, s)
  assert pano.shape == (out_h, out_w, 3) and pano.dtype == np.uint8
  np.testing.assert_array_equal(pano[0, 0], (top, side, 0))  # L0 top-left of its crop
  np.testing.assert_array_equal(pano[0, w - 2 * side], (top, 0, 1))  # F0 keeps its full width
  np.testing.assert_array_equal(pano[-1, -1], (h - top - 1, w - side - 1, 2))  # R0 bottom-right
  small = F.stitch_panorama(images, F.FRONT_CAMERAS, F.FeatureSettings(image_size=(32, 128)))
  assert small.shape == (32, 128, 3)


@pytest.mark.parametrize("fast", [True, False])
def test_panoramas_order_cameras_left_to_right(tmp_path, fast):
  scene = hand_scene(tmp_path)
  s = F.FeatureSettings(image_size=(16, 64), fast_jpeg_decode=fast)
  views = F.frame_panoramas(scene, CURRENT, s)
  assert views.shape == (2, 16, 64, 3) and views.dtype == np.uint8
  # 192 px images: side crops keep 108 px, F0/B0 192 px, so the views split 17 / 30 / 17 columns.
  front, rear = ("CAM_L0", "CAM_F0", "CAM_R0"), ("CAM_L2", "CAM_B0", "CAM_R2")
  for view, cams in ((0, front), (1, rear)):
    for column, cam in zip((8, 32, 56), cams, strict=True):
      np.testing.assert_allclose(views[view, 8, column], CAMERA_COLORS[cam], atol=10)


def test_fast_decode_matches_full_decode(tmp_path):
  scene = hand_scene(tmp_path)
  fast = F.load_panorama(scene, CURRENT, F.FRONT_CAMERAS, F.FeatureSettings(image_size=(16, 64)))
  full = F.load_panorama(
    scene, CURRENT, F.FRONT_CAMERAS, F.FeatureSettings(image_size=(16, 64), fast_jpeg_decode=False)
  )
  assert np.abs(fast.astype(int) - full.astype(int)).mean() < 3


# ---------------------------------------------------------------------------------------------
# Status, trajectory, future frame


def test_status_vector_and_ego_motion(tmp_path, tiny_map):
  f = F.compute_features(hand_scene(tmp_path), tiny_map, F.FeatureSettings(image_size=(16, 64)))
  np.testing.assert_allclose(f["status"], [0, 0, 1, 0, 5.0, 0.5, 1.0, -0.2], rtol=1e-6)
  np.testing.assert_allclose(f["ego_motion"], [5.0, 0.5, 1.0, -0.2], rtol=1e-6)
  assert f["status"].dtype == np.float32 and f["ego_motion"].dtype == np.float32


def test_trajectory_is_in_the_current_ego_frame(tmp_path, tiny_map):
  scene = hand_scene(tmp_path, origin=(130.0, -40.0, 2.3))
  f = F.compute_features(scene, tiny_map, F.FeatureSettings(image_size=(16, 64)))
  expected = np.stack([local_pose(k) for k in range(1, 9)])
  assert f["trajectory"].shape == (8, 3) and f["trajectory"].dtype == np.float32
  np.testing.assert_allclose(f["trajectory"], expected, atol=1e-5)
  assert bool(f["has_trajectory"])


def test_has_future_at_a_logs_end(tmp_path, tiny_map):
  s = F.FeatureSettings(image_size=(16, 64))
  with_future = F.compute_features(hand_scene(tmp_path / "a"), tiny_map, s)
  assert bool(with_future["has_future"])
  np.testing.assert_allclose(
    with_future["future_images"][0, 8, 32], CAMERA_COLORS["CAM_F0"], atol=10
  )
  # The log ends two frames after the current one: no frame t + 1.5 s, no full trajectory.
  at_end = F.compute_features(hand_scene(tmp_path / "b", num_frames=CURRENT + 3), tiny_map, s)
  assert not bool(at_end["has_future"]) and not bool(at_end["has_trajectory"])
  assert at_end["future_images"].shape == (2, 16, 64, 3) and not at_end["future_images"].any()
  assert not at_end["trajectory"].any()
  # The future frame exists but one of its images is missing.
  scene = hand_scene(tmp_path / "c", missing=((CURRENT + 3, "CAM_B0"),))
  assert not bool(F.compute_features(scene, tiny_map, s)["has_future"])


def test_missing_current_image_raises_and_history_fallback(tmp_path, tiny_map):
  s = F.FeatureSettings(image_size=(16, 64))
  scene = hand_scene(tmp_path / "a", missing=((CURRENT, "CAM_F0"),))
  with pytest.raises(SensorFileError, match="CAM_F0"):
    F.compute_features(scene, tiny_map, s)
  scene = hand_scene(tmp_path / "b", missing=((CURRENT - 1, "CAM_R2"),))
  with pytest.raises(SensorFileError, match="CAM_R2"):
    F.compute_features(scene, tiny_map, s)
  lenient = F.FeatureSettings(image_size=(16, 64), allow_missing_history=True)
  f = F.compute_features(scene, tiny_map, lenient)
  np.testing.assert_array_equal(f["images"][1], f["images"][0])


# ---------------------------------------------------------------------------------------------
# BEV labels and agents


def test_bev_labels_known_map_and_boxes(tmp_path, tiny_map):
  boxes = [
    (10.0, -2.0, 0, 4.0, 2.0, 1.5, 0.0),  # vehicle over lane 11's centerline
    (10.0, -2.0, 0, 1.0, 1.0, 1.0, 0.0),  # barrier under that vehicle
    (12.0, 3.0, 0, 1.0, 1.0, 1.8, 0.0),  # pedestrian on lane 12
    (8.0, 5.0, 0, 1.0, 1.0, 1.0, 0.0),  # traffic cone between lane and walkway
    (20.0, -10.0, 0, 4.0, 2.0, 1.5, np.pi / 2),  # vehicle turned across
    (25.0, 0.0, 0, 4.0, 2.0, 1.5, 0.0),  # vehicle with a pedestrian in front of it
    (25.0, 0.0, 0, 0.5, 0.5, 1.8, 0.0),
  ]
  names = ["vehicle", "barrier", "pedestrian", "traffic_cone", "vehicle", "vehicle", "pedestrian"]
  s = F.FeatureSettings(image_size=(16, 64))
  labels = F.compute_features(hand_scene(tmp_path, boxes=boxes, names=names), tiny_map, s)[
    "bev_labels"
  ]
  assert labels.shape == (128, 256) and labels.dtype == np.uint8
  expect = {
    (5.0, 1.0): F.BEV_ROAD,  # lane 12 (global x 35)
    (5.0, 7.0): F.BEV_WALKWAY,  # walkway y 6..8
    (5.0, 2.0): F.BEV_CENTERLINE,  # lane 12's baseline y = 2
    (31.0, -2.0): F.BEV_CENTERLINE,  # lane 21's baseline (global x 61)
    (31.0, -1.0): F.BEV_ROAD,  # lane 21
    (25.0, 5.0): F.BEV_ROAD,  # intersection y -6..6
    (25.0, -5.0): F.BEV_ROAD,
    (5.0, -5.0): F.BEV_BACKGROUND,  # beside the road
    (5.0, 5.0): F.BEV_BACKGROUND,  # between lane 12 and the walkway
    (10.0, -2.0): F.BEV_VEHICLE,  # over the centerline and the barrier
    (12.0, 3.0): F.BEV_PEDESTRIAN,
    (8.0, 5.0): F.BEV_STATIC_OBJECT,
    (20.0, -11.5): F.BEV_VEHICLE,  # turned box: 4 m along y
    (21.6, -10.0): F.BEV_BACKGROUND,  # ... and 2 m along x
    (25.0, 0.0): F.BEV_PEDESTRIAN,  # pedestrians are painted after vehicles
    (24.0, 0.0): F.BEV_VEHICLE,
  }
  for (x, y), label in expect.items():
    assert labels[cell(x, y, s)] == label, (x, y, labels[cell(x, y, s)], label)
  assert set(np.unique(labels)) == set(range(7))


def test_bev_labels_follow_the_ego_heading(tiny_map):
  s = F.FeatureSettings()
  ego = np.array([40.0, -10.0, np.pi / 2])  # looking along global +y: ego x = global y + 10
  labels = F.bev_semantic_map(tiny_map, ego, None, s)
  expect = {
    (17.0, 0.0): F.BEV_WALKWAY,  # global (40, 7)
    (11.0, 0.0): F.BEV_ROAD,  # global (40, 1): lane 12
    (11.0, 10.0): F.BEV_ROAD,  # global (30, 1)
    (12.1, 0.0): F.BEV_CENTERLINE,  # global y 2.1
    (9.0, 0.0): F.BEV_ROAD,
    (8.1, 0.0): F.BEV_CENTERLINE,  # lane 11's baseline y = -2
    (5.0, 0.0): F.BEV_BACKGROUND,  # global (40, -5)
    (5.0, -12.0): F.BEV_ROAD,  # global (52, -5): intersection
    (5.0, 12.0): F.BEV_BACKGROUND,  # global (28, -5)
  }
  for (x, y), label in expect.items():
    assert labels[cell(x, y, s)] == label, (x, y, labels[cell(x, y, s)], label)


def test_bev_resolution_follows_the_settings(tiny_map):
  s = F.FeatureSettings(bev_size=(16, 32), bev_pixel_size=2.0)
  labels = F.bev_semantic_map(tiny_map, np.array([30.0, 0.0, 0.0]), None, s)
  assert labels.shape == (16, 32)
  assert labels[cell(5.0, 7.0, s)] == F.BEV_WALKWAY
  assert labels[cell(25.0, 5.0, s)] == F.BEV_ROAD  # intersection, away from centerlines
  assert labels[cell(5.0, -2.0, s)] == F.BEV_CENTERLINE


def test_agent_targets_keep_the_nearest_vehicles():
  boxes = np.array(
    [
      [20.0, 0.0, 0, 4.0, 2.0, 1.5, 0.1],
      [3.0, 4.0, 0, 4.5, 2.1, 1.5, 0.2],  # distance 5: nearest
      [-10.0, 0.0, 0, 4.0, 2.0, 1.5, 0.3],
      [1.0, 1.0, 0, 0.5, 0.5, 1.8, 0.0],  # pedestrian: not an agent
      [40.0, 0.0, 0, 4.0, 2.0, 1.5, 0.0],  # beyond 32 m
      [8.0, -31.0, 0, 4.0, 2.0, 1.5, 0.4],
    ]
  )
  names = np.array(["vehicle", "vehicle", "vehicle", "pedestrian", "vehicle", "vehicle"])
  text = np.array([str(i) for i in range(6)])
  ann = Annotations(boxes, names, np.zeros((6, 3)), text, text)
  states, labels = F.agent_targets(ann, F.FeatureSettings(num_agents=3))
  assert states.shape == (3, 5) and labels.tolist() == [True, True, True]
  np.testing.assert_allclose(states[:, :2], [[3, 4], [-10, 0], [20, 0]])
  np.testing.assert_allclose(states[0], [3.0, 4.0, 0.2, 4.5, 2.1], rtol=1e-6)
  states, labels = F.agent_targets(ann, F.FeatureSettings(num_agents=30))
  assert labels.sum() == 4 and not states[4:].any()
  states, labels = F.agent_targets(None, F.FeatureSettings(num_agents=2))
  assert not labels.any() and states.shape == (2, 5)


# ---------------------------------------------------------------------------------------------
# Ground-truth BEV rasters (perception="bev_raster")


RASTER = F.FeatureSettings(perception="bev_raster", raster_size=(96, 64), raster_pixel_size=0.5)


def raster_cell(x: float, y: float, settings: F.FeatureSettings = RASTER) -> tuple[int, int]:
  """Raster (row, column) holding ego-frame point (x, y)."""
  p = settings.raster_pixel_size
  return int(np.floor((x - settings.raster_x_min) / p)), int(np.floor(y / p)) + 32


def test_raster_channels_known_map_boxes_history_and_lights(tmp_path, tiny_map):
  boxes = [
    (10.0, -2.0, 0, 4.0, 2.0, 1.5, 0.0),  # vehicle on lane 11
    (12.0, 3.0, 0, 1.0, 1.0, 1.8, 0.0),  # pedestrian on lane 12
    (-5.0, 2.0, 0, 4.0, 2.0, 1.5, 0.0),  # vehicle behind the ego: the raster sees 8 m back
  ]
  names = ["vehicle", "pedestrian", "vehicle"]
  scene = hand_scene(
    tmp_path, boxes=boxes, names=names, image_frames=(), lights=[("31", True)]
  )  # no camera file: the raster path reads none
  out = F.compute_features(scene, tiny_map, RASTER)
  raster = out["images"]
  assert raster.shape == (1, 1, 96, 64, len(F.RASTER_CHANNELS)) and raster.dtype == np.uint8
  assert set(np.unique(raster)) == {0, 1}
  ch = {name: raster[0, 0, ..., k] for k, name in enumerate(F.RASTER_CHANNELS)}
  assert ch["road"][raster_cell(5.0, 1.0)] and not ch["road"][raster_cell(5.0, -5.0)]
  assert ch["walkway"][raster_cell(5.0, 7.0)] and ch["centerline"][raster_cell(5.0, 2.0)]
  assert ch["road"][raster_cell(5.0, 2.0)]  # own channel: the centerline paints over nothing
  assert ch["vehicle"][raster_cell(10.0, -2.0)] and ch["vehicle"][raster_cell(-5.0, 2.0)]
  assert ch["pedestrian"][raster_cell(12.0, 3.0)] and not ch["pedestrian"][raster_cell(10, -2)]
  # the boxes 0.5 s before, moved into this frame: the ego drove 2 m since, so they sit ~2 m
  # nearer (the boxes are fixed in each frame's ego coordinates in this hand scene)
  before_pose = local_pose(-1)
  moved = compose(before_pose, (10.0, -2.0, 0.0))
  assert ch["vehicle_before"][raster_cell(moved[0], moved[1])]
  assert not ch["vehicle_before"][raster_cell(11.8, -2.0)]  # the front of the box at t
  assert ch["vehicle"][raster_cell(11.8, -2.0)]
  # connector 31 (global x 50..60, y -4..0; the ego at global x 30) is red
  assert ch["red_light"][raster_cell(25.0, -2.0)] and not ch["red_light"][raster_cell(15, -2)]
  assert not ch["green_light"].any()
  green = F.compute_features(
    hand_scene(tmp_path, image_frames=(), lights=[("31", False)]), tiny_map, RASTER
  )["images"][0, 0]
  assert green[raster_cell(25.0, -2.0) + (F.RASTER_CHANNELS.index("green_light"),)] == 1
  assert not green[..., F.RASTER_CHANNELS.index("red_light")].any()
  # the future teacher is the raster of frame t + 1.5 s, drawn in that frame's coordinates
  assert out["has_future"] and out["future_images"].shape == (1, 96, 64, len(F.RASTER_CHANNELS))
  future = F.bev_raster(scene, tiny_map, CURRENT + RASTER.future_frame_offset, RASTER)
  np.testing.assert_array_equal(out["future_images"][0], future)
  assert not np.array_equal(future, raster[0, 0])
  # the targets do not depend on what the encoder sees
  camera = F.FeatureSettings(image_size=(16, 64))
  with_images = hand_scene(tmp_path, boxes=boxes, names=names)
  np.testing.assert_array_equal(
    out["bev_labels"], F.compute_features(with_images, tiny_map, camera)["bev_labels"]
  )


def test_raster_at_a_logs_end_has_no_future(tmp_path, tiny_map):
  scene = hand_scene(tmp_path, num_frames=CURRENT + 2, image_frames=())
  out = F.compute_features(scene, tiny_map, RASTER)
  assert not out["has_future"] and not out["future_images"].any()


def test_raster_settings_and_camera_hash():
  camera = F.FeatureSettings()
  assert "perception" not in camera.to_dict() and "raster_size" not in camera.to_dict()
  assert RASTER.to_dict()["perception"] == "bev_raster"
  assert RASTER.content_hash() != camera.content_hash()
  assert F.FeatureSettings.from_dict(RASTER.to_dict()) == RASTER
  assert F.FeatureSettings.from_dict(camera.to_dict()) == camera
  with pytest.raises(ValueError, match="perception must be one of"):
    F.FeatureSettings(perception="lidar")
  with pytest.raises(ValueError, match="raster_size"):
    F.FeatureSettings(raster_size=(0, 4))
  config = load_config(ROOT / "configs" / "demo.py", ["model.perception=bev_raster"])
  s = build.feature_settings(config)
  assert s.perception == "bev_raster" and s.raster_size == (48, 64) and s.raster_pixel_size == 1.0


# ---------------------------------------------------------------------------------------------
# Settings


def test_settings_from_configs_and_hash():
  demo = build.feature_settings(load_config(ROOT / "configs" / "demo.py"))
  navtrain = build.feature_settings(load_config(ROOT / "configs" / "navtrain.py"))
  assert demo.image_size == (64, 256) and demo.bev_size == (32, 64) and demo.bev_pixel_size == 1.0
  assert navtrain.image_size == (512, 2048) and navtrain.bev_size == (128, 256)
  assert navtrain.bev_pixel_size == 0.25 and navtrain.future_frame_offset == 3
  assert demo.content_hash() != navtrain.content_hash()
  assert F.FeatureSettings.from_dict(json.loads(json.dumps(demo.to_dict()))) == demo
  assert F.FeatureSettings.from_dict(demo.to_dict()).content_hash() == demo.content_hash()
  with pytest.raises(ValueError, match="crop_sides"):
    F.FeatureSettings(crop_sides=0.6)
  with pytest.raises(ValueError, match="image_size"):
    F.FeatureSettings(image_size=(0, 10))
