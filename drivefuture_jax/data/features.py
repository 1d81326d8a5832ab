"""Features and targets of one scene, as NAVSIM's TransFuser builds them (host side, numpy).

Inputs the model sees:

* `images` (F=2, V=2, H, W, 3) uint8: for the current frame and the frame 0.5 s before it, the
  front panorama (L0, F0, R0) and the rear panorama (L2, B0, R2). Every camera is cropped as
  TransFuser crops 1920x1080 images (`l0[28:-28, 416:-416]`, `f0[28:-28]`), written as fractions
  of the image so that images of any size share the code, stitched left to right and resized to
  `image_size` (H, W).
* `status` (8,) float32: driving command one-hot (4), velocity (2), acceleration (2).
* `ego_motion` (4,) float32: (vx, vy, ax, ay) of the current frame, for the kinematic rollout.

Targets:

* `trajectory` (T, 3) float32: the human future (x, y, heading) in the current rear-axle frame,
  with `has_trajectory` () bool (false where the scene holds fewer than T future frames).
* `bev_labels` (Hb, Wb) uint8: 7 classes painted in NAVSIM's order (road, walkways, centerline,
  static objects, vehicles, pedestrians; later classes overwrite earlier ones). Row i covers
  x in [i p, (i + 1) p) ahead of the rear axle and column j covers y in [(j - Wb/2) p,
  (j + 1 - Wb/2) p) (left positive), p the pixel size: NAVSIM's map after `rot90(...)[::-1]`.
* `future_images` (V, H, W, 3) uint8: the panoramas of the frame `future_frame_offset` frames
  after the current one (t + t_f), with `has_future` () bool (false where the scene ends earlier
  or an image of that frame is missing; the images are then zero).
* `agent_states` (A, 5) float32 (x, y, heading, length, width) of the A nearest vehicles within
  `agent_range` metres (|x|, |y|), `agent_labels` (A,) bool marking the filled rows.

With `perception="bev_raster"` (privileged perception, for analysis: not the paper's model) the
model sees ground-truth rasters instead of cameras, and `images` / `future_images` hold them as a
one-view, one-frame "image" of C channels: `images` (1, 1, Hr, Wr, C) and `future_images`
(1, Hr, Wr, C) uint8 in {0, 1} (`bev_raster`; channels `RASTER_CHANNELS`: the map, the boxes of
the frame and of the frame 0.5 s before it drawn in the frame's own ego coordinates, and the
traffic-light state of the controlled lane connectors). No camera file is read for it.

Shapes by name: F frames, V views, H x W panorama, Hb x Wb BEV grid, Hr x Wr raster, C raster
channels, T poses, A agents.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from PIL import Image, ImageDraw, UnidentifiedImageError

from drivefuture_jax import paper
from drivefuture_jax.data.errors import SensorFileError
from drivefuture_jax.data.logs import Annotations
from drivefuture_jax.data.scenes import Scene
from drivefuture_jax.geometry import box_corners, global_to_local_points, local_to_global_points

FEATURE_VERSION = 1
"""Bumped whenever the way features are computed changes; part of the settings hash."""

FRONT_CAMERAS = paper.FRONT_CAMERAS
REAR_CAMERAS = paper.REAR_CAMERAS
SIDE_CROPPED_CAMERAS = frozenset({"CAM_L0", "CAM_R0", "CAM_L1", "CAM_R1", "CAM_L2", "CAM_R2"})
"""Cameras TransFuser also crops at the left and right (the side views); F0 and B0 keep their
full width."""

TRANSFUSER_CROP_TOP_BOTTOM = paper.CROP_TOP_BOTTOM
TRANSFUSER_CROP_SIDES = paper.CROP_SIDES

BEV_BACKGROUND, BEV_ROAD, BEV_WALKWAY, BEV_CENTERLINE = 0, 1, 2, 3
BEV_STATIC_OBJECT, BEV_VEHICLE, BEV_PEDESTRIAN = 4, 5, 6
NUM_BEV_CLASSES = 7
STATIC_OBJECT_NAMES = ("czone_sign", "barrier", "traffic_cone", "generic_object")
VEHICLE_NAMES = ("vehicle",)
PEDESTRIAN_NAMES = ("pedestrian",)
CENTERLINE_WIDTH_PX = 2

ROAD_LAYERS = ("lanes_polygons", "intersections")
WALKWAY_LAYERS = ("walkways",)
CENTERLINE_LAYERS = ("lanes_polygons", "lane_connectors")

PERCEPTIONS = ("camera", "bev_raster")
"""What the encoder sees: the cameras (the paper's model) or ground-truth BEV rasters."""

RASTER_CHANNELS = (
  "road",
  "walkway",
  "centerline",
  "static_object",
  "vehicle",
  "pedestrian",
  "vehicle_before",
  "pedestrian_before",
  "red_light",
  "green_light",
)
"""Channels of a BEV raster: map layers as the BEV labels draw them (each its own channel, so
nothing is painted over), the vehicle and pedestrian boxes of the frame and of the frame
`history_offset` frames before it (motion and heading; in the frame's own ego coordinates),
and the lane connectors whose light is red or not red (`green_light`)."""

FEATURE_KEYS = (
  "images",
  "status",
  "ego_motion",
  "trajectory",
  "has_trajectory",
  "bev_labels",
  "future_images",
  "has_future",
  "agent_states",
  "agent_labels",
)
"""Keys of the dict `compute_features` returns (besides `token`)."""


def _pair(value: Any, name: str) -> tuple[int, int]:
  try:
    a, b = (int(v) for v in value)
  except (TypeError, ValueError):
    raise ValueError(f"FeatureSettings.{name} should be two integers, got {value!r}") from None
  if a < 1 or b < 1:
    raise ValueError(f"FeatureSettings.{name} must be positive, got {value!r}")
  return a, b


@dataclasses.dataclass(frozen=True, kw_only=True)
class FeatureSettings:
  """Everything that decides the cached features; its `content_hash` names a cache.

  Attributes:
    image_size: (H, W) of each stitched panorama (2048x512 for navtrain: (512, 2048)).
    crop_top_bottom: fraction of the image height cut at the top and at the bottom of every
      camera (TransFuser: 28 / 1080).
    crop_sides: fraction of the image width cut at the left and right of the side cameras
      (TransFuser: 416 / 1920).
    front_cameras: cameras of the front panorama, left to right.
    rear_cameras: cameras of the rear panorama, left to right.
    history_offset: frames between the current frame and the second input frame (1 = 0.5 s).
    future_frame_offset: frames between the current frame and the future frame (3 = 1.5 s).
    num_poses: T, poses of the trajectory target (0.5 s apart).
    bev_size: (Hb, Wb) of the BEV label map.
    bev_pixel_size: metres per BEV cell.
    map_radius: map objects intersecting this disc around the ego are drawn (metres).
    num_agents: A, vehicle boxes kept for agent heads.
    agent_range: vehicles with |x| and |y| within this many metres count.
    jpeg_quality: quality of the cached panorama JPEGs (1..95).
    allow_missing_history: where the previous frame's images are missing (NAVSIM's navtrain
      download "without history"), repeat the current frame instead of skipping the token.
    fast_jpeg_decode: decode camera JPEGs at a reduced scale (1/2, 1/4, 1/8, in the DCT
      domain) when the panorama is shrunk at least that much anyway.
    perception: "camera" (panoramas, the paper's) or "bev_raster" (ground-truth rasters).
    raster_size: (Hr, Wr) cells of a BEV raster (rows along x, columns along y).
    raster_pixel_size: metres per raster cell.
    raster_x_min: x (metres, ego frame) of the raster's first row; negative sees behind.
  """

  image_size: tuple[int, int] = paper.IMAGE_SIZE
  crop_top_bottom: float = TRANSFUSER_CROP_TOP_BOTTOM
  crop_sides: float = TRANSFUSER_CROP_SIDES
  front_cameras: tuple[str, ...] = FRONT_CAMERAS
  rear_cameras: tuple[str, ...] = REAR_CAMERAS
  history_offset: int = 1
  future_frame_offset: int = paper.FUTURE_FRAME_OFFSET
  num_poses: int = paper.HORIZON
  bev_size: tuple[int, int] = paper.BEV_SIZE
  bev_pixel_size: float = paper.BEV_PIXEL_SIZE
  map_radius: float = 32.0
  num_agents: int = 30
  agent_range: float = 32.0
  jpeg_quality: int = 90
  allow_missing_history: bool = False
  fast_jpeg_decode: bool = True
  perception: str = "camera"
  raster_size: tuple[int, int] = (96, 128)
  raster_pixel_size: float = 0.5
  raster_x_min: float = -8.0

  def __post_init__(self):
    if self.perception not in PERCEPTIONS:
      raise ValueError(
        f"FeatureSettings.perception must be one of {PERCEPTIONS}, got {self.perception!r}"
      )
    object.__setattr__(self, "raster_size", _pair(self.raster_size, "raster_size"))
    object.__setattr__(self, "raster_x_min", float(self.raster_x_min))
    object.__setattr__(self, "image_size", _pair(self.image_size, "image_size"))
    object.__setattr__(self, "bev_size", _pair(self.bev_size, "bev_size"))
    for name in ("front_cameras", "rear_cameras"):
      cams = tuple(str(c) for c in getattr(self, name))
      if not cams:
        raise ValueError(f"FeatureSettings.{name} must name at least one camera")
      object.__setattr__(self, name, cams)
    for name in ("crop_top_bottom", "crop_sides"):
      value = float(getattr(self, name))
      if not 0.0 <= value < 0.5:
        raise ValueError(f"FeatureSettings.{name} must be a fraction in [0, 0.5), got {value}")
      object.__setattr__(self, name, value)
    for name in ("history_offset", "future_frame_offset", "num_poses", "num_agents"):
      value = getattr(self, name)
      if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"FeatureSettings.{name} must be a positive integer, got {value!r}")
      object.__setattr__(self, name, int(value))
    for name in ("bev_pixel_size", "map_radius", "agent_range", "raster_pixel_size"):
      value = float(getattr(self, name))
      if not value > 0:
        raise ValueError(f"FeatureSettings.{name} must be positive, got {value}")
      object.__setattr__(self, name, value)
    if not 1 <= int(self.jpeg_quality) <= 95:
      raise ValueError(f"FeatureSettings.jpeg_quality must be in 1..95, got {self.jpeg_quality}")
    object.__setattr__(self, "jpeg_quality", int(self.jpeg_quality))

  def to_dict(self) -> dict[str, Any]:
    """JSON-ready settings (tuples as lists) with the feature version.

    The raster fields are left out of a camera cache's settings (they decide nothing there), so
    camera caches keep the names they had before rasters existed.
    """
    out = {"feature_version": FEATURE_VERSION}
    for key, value in dataclasses.asdict(self).items():
      if self.perception == "camera" and key in _RASTER_FIELDS:
        continue
      out[key] = list(value) if isinstance(value, tuple) else value
    return out

  @classmethod
  def from_dict(cls, data: Mapping[str, Any]) -> FeatureSettings:
    """Inverse of `to_dict` (the feature version is not checked here)."""
    fields = {f.name for f in dataclasses.fields(cls)}
    return cls(
      **{k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in fields}
    )

  def content_hash(self) -> str:
    """sha256 (hex) of `to_dict`: equal hashes, equal features."""
    text = json.dumps(self.to_dict(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


_RASTER_FIELDS = ("perception", "raster_size", "raster_pixel_size", "raster_x_min")


# ---------------------------------------------------------------------------------------------
# Cameras and panoramas


def crop_box(width: int, height: int, camera: str, settings: FeatureSettings) -> tuple[int, ...]:
  """TransFuser's crop of one camera image, for an image of any size.

  Args:
    width: image width in pixels.
    height: image height in pixels.
    camera: camera name (side cameras are cropped left and right as well).
    settings: the crop fractions.

  Returns:
    (left, top, right, bottom) pixel box; from 1920x1080, L0 gives (416, 28, 1504, 1052).
  """
  top = round(height * settings.crop_top_bottom)
  side = round(width * settings.crop_sides) if camera in SIDE_CROPPED_CAMERAS else 0
  return side, top, width - side, height - top


def _open_image(path: Path, camera: str) -> Image.Image:
  try:
    image = Image.open(path)
  except FileNotFoundError:
    raise SensorFileError(
      f"camera image {path} ({camera}) does not exist: download the sensor blobs of this split "
      "into OPENSCENE_DATA_ROOT/sensor_blobs/ (the token is skipped and listed meanwhile)"
    ) from None
  except (UnidentifiedImageError, OSError, ValueError) as e:
    raise SensorFileError(
      f"camera image {path} ({camera}) cannot be decoded ({e}): download it again"
    ) from e
  return image


def _decode(image: Image.Image, path: Path, camera: str) -> np.ndarray:
  try:
    rgb = image.convert("RGB") if image.mode != "RGB" else image
    rgb.load()
    return np.asarray(rgb)
  except (OSError, ValueError) as e:
    raise SensorFileError(
      f"camera image {path} ({camera}) is truncated or corrupt ({e}): download it again"
    ) from e
  finally:
    image.close()


def camera_paths(scene: Scene, frame_index: int, cameras: Sequence[str]) -> list[Path]:
  """Files of `cameras` in frame `frame_index` of `scene`.

  Raises:
    SensorFileError: the scene has no sensor folder or the frame stores no such camera.
  """
  if scene.sensor_root is None:
    raise SensorFileError(
      f"scene {scene.token} was loaded without sensors: load the split with sensors=True"
    )
  frame = scene.frames[frame_index]
  out = []
  for name in cameras:
    if name not in frame.cameras:
      raise SensorFileError(
        f"scene {scene.token} frame {frame_index} ({frame.token}) stores no {name} image "
        f"(stored: {sorted(frame.cameras)})"
      )
    out.append(scene.sensor_root / frame.cameras[name].data_path)
  return out


def stitch_panorama(
  images: Sequence[np.ndarray], cameras: Sequence[str], settings: FeatureSettings
) -> np.ndarray:
  """Crops the camera images, stitches them left to right and resizes to `image_size`.

  Args:
    images: per camera an (H_img, W_img, 3) uint8 image, all of one height.
    cameras: their names, in panorama order.
    settings: crops and output size.

  Returns:
    (H, W, 3) uint8 panorama.
  """
  crops = []
  for image, name in zip(images, cameras, strict=True):
    left, top, right, bottom = crop_box(image.shape[1], image.shape[0], name, settings)
    crops.append(image[top:bottom, left:right])
  heights = {c.shape[0] for c in crops}
  if len(heights) != 1:
    shapes = {n: i.shape for n, i in zip(cameras, images, strict=True)}
    raise SensorFileError(f"cameras {list(cameras)} have different image sizes {shapes}")
  panorama = np.concatenate(crops, axis=1)
  h, w = settings.image_size
  if panorama.shape[:2] == (h, w):
    return np.ascontiguousarray(panorama)
  resized = Image.fromarray(panorama).resize((w, h), Image.Resampling.BILINEAR)
  return np.asarray(resized)


def load_panorama(
  scene: Scene, frame_index: int, cameras: Sequence[str], settings: FeatureSettings
) -> np.ndarray:
  """Decodes, crops and stitches the panorama of one frame.

  JPEGs are decoded at the smallest DCT scale (1, 1/2, 1/4, 1/8) that still leaves the stitched
  crop at least `image_size`, when `fast_jpeg_decode` is on; crops are fractions, so they cut
  the same part of the scene at any scale.

  Args:
    scene: the scene.
    frame_index: index into `scene.frames`.
    cameras: the panorama's cameras, left to right.
    settings: crops, output size and decoding.

  Returns:
    (H, W, 3) uint8 panorama.

  Raises:
    SensorFileError: an image is missing or cannot be decoded.
  """
  paths = camera_paths(scene, frame_index, cameras)
  opened = []
  try:
    for path, name in zip(paths, cameras, strict=True):
      opened.append(_open_image(path, name))
  except SensorFileError:
    for image in opened:
      image.close()
    raise
  if settings.fast_jpeg_decode and all(im.format == "JPEG" for im in opened):
    full_w = 0
    for im, name in zip(opened, cameras, strict=True):
      left, top, right, bottom = crop_box(*im.size, name, settings)
      full_w += right - left
    full_h = bottom - top
    scale = min(full_w / settings.image_size[1], full_h / settings.image_size[0])
    if scale >= 2.0:
      for im in opened:
        w, h = im.size
        im.draft("RGB", (math.ceil(w / scale), math.ceil(h / scale)))
  images = [_decode(im, p, n) for im, p, n in zip(opened, paths, cameras, strict=True)]
  return stitch_panorama(images, cameras, settings)


def frame_panoramas(scene: Scene, frame_index: int, settings: FeatureSettings) -> np.ndarray:
  """(V, H, W, 3) uint8 front and rear panoramas of one frame."""
  return np.stack(
    [
      load_panorama(scene, frame_index, settings.front_cameras, settings),
      load_panorama(scene, frame_index, settings.rear_cameras, settings),
    ]
  )


# ---------------------------------------------------------------------------------------------
# Ego status and trajectory


def status_feature(scene: Scene) -> np.ndarray:
  """TransFuser's status: (8,) float32 command one-hot (4), velocity (2), acceleration (2)."""
  f = scene.current_frame
  return np.concatenate([f.driving_command, f.ego_velocity, f.ego_acceleration]).astype(np.float32)


def ego_motion(scene: Scene) -> np.ndarray:
  """(4,) float32 (vx, vy, ax, ay) of the current frame in the ego frame."""
  f = scene.current_frame
  return np.concatenate([f.ego_velocity, f.ego_acceleration]).astype(np.float32)


def trajectory_target(scene: Scene, num_poses: int) -> tuple[np.ndarray, bool]:
  """The human future in the current rear-axle frame (NAVSIM's `get_future_trajectory`).

  Args:
    scene: the scene.
    num_poses: T.

  Returns:
    ((T, 3) float32 (x, y, heading), True), or zeros and False where the scene holds fewer
    than T future frames (stage-2 and private-test scenes).
  """
  h = scene.metadata.num_history_frames
  if h + num_poses > len(scene.frames):
    return np.zeros((num_poses, 3), np.float32), False
  return scene.future_trajectory(num_poses).astype(np.float32), True


# ---------------------------------------------------------------------------------------------
# BEV semantic labels


class BevCanvas:
  """A BEV label map being painted; metric ego-frame geometry in, class indices out.

  Args:
    bev_size: (Hb, Wb) cells, rows along x (ahead), columns along y.
    pixel_size: metres per cell.
    x_min: x (metres) of row 0's near edge: 0 for the BEV labels, negative to see behind.
  """

  def __init__(self, bev_size: tuple[int, int], pixel_size: float, x_min: float = 0.0):
    self.bev_size = bev_size
    self.pixel_size = pixel_size
    self.x_min = x_min
    # PIL's image x axis is our row (ego x), its y axis our column (ego y + Wb/2).
    self._image = Image.new("L", (bev_size[0], bev_size[1]), BEV_BACKGROUND)
    self._draw = ImageDraw.Draw(self._image)

  def pixels(self, xy: np.ndarray) -> list[tuple[int, int]]:
    """(N, 2) ego-frame metres -> the cells holding them, as PIL (x, y) vertices."""
    cells = np.asarray(xy, np.float64) - np.asarray([self.x_min, 0.0])
    cells = np.floor(cells / self.pixel_size)
    cells[:, 1] += self.bev_size[1] / 2
    cells = np.clip(cells, -1e6, 1e6).astype(np.int64)
    return [(int(a), int(b)) for a, b in cells]

  def fill(self, polygon_xy: np.ndarray, label: int) -> None:
    """Fills a polygon (N, 2) (ego frame, metres) with `label`."""
    if len(polygon_xy) >= 3:
      self._draw.polygon(self.pixels(polygon_xy), fill=label)

  def line(self, line_xy: np.ndarray, label: int, width: int) -> None:
    """Draws a polyline (N, 2) (ego frame, metres) `width` cells wide."""
    if len(line_xy) >= 2:
      self._draw.line(self.pixels(line_xy), fill=label, width=width)

  def labels(self) -> np.ndarray:
    """(Hb, Wb) uint8 labels."""
    return np.ascontiguousarray(np.asarray(self._image).T)


@functools.lru_cache(maxsize=8)
def _baseline_rows(nuplan_map: Any) -> dict[str, int]:
  """Lane or lane-connector id -> row of its baseline path (first one, as `baseline_path`)."""
  layer = nuplan_map.layer("baseline_paths")
  rows: dict[str, int] = {}
  for column in ("lane_fid", "lane_connector_fid"):
    for row, key in enumerate(layer.column(column).tolist()):
      if key and key not in rows:
        rows[key] = row
  return rows


def _exteriors(geometry: Any) -> list[np.ndarray]:
  parts = shapely.get_parts(geometry)
  return [shapely.get_coordinates(p.exterior)[:, :2] for p in parts if p.geom_type == "Polygon"]


def _map_layer_geometries(nuplan_map: Any, layer: str, point, radius: float) -> list:
  if layer not in nuplan_map.layers:
    return []
  lyr = nuplan_map.layers[layer]
  return [lyr.geometries[lyr.row(i)] for i in lyr.ids_within(point, radius)]


def _boxes_of(annotations: Annotations | None, names: Sequence[str]) -> np.ndarray:
  if annotations is None or len(annotations) == 0:
    return np.zeros((0, 7))
  return annotations.boxes[np.isin(annotations.names, names)]


def _map_shapes(nuplan_map: Any, ego_pose: np.ndarray, radius: float):
  """The map objects the BEV labels draw, in the ego frame, in drawing order.

  Yields (label, polygon or polyline (N, 2) metres, is_line): road (lane and intersection
  polygons, exteriors), walkways, then centerlines (the baseline paths of lanes and lane
  connectors).
  """
  point = (float(ego_pose[0]), float(ego_pose[1]))
  for layer_names, label in ((ROAD_LAYERS, BEV_ROAD), (WALKWAY_LAYERS, BEV_WALKWAY)):
    for layer in layer_names:
      for geometry in _map_layer_geometries(nuplan_map, layer, point, radius):
        for ring in _exteriors(geometry):
          yield label, global_to_local_points(ring, ego_pose), False
  baselines = nuplan_map.layer("baseline_paths")
  rows = _baseline_rows(nuplan_map)
  for layer in CENTERLINE_LAYERS:
    for object_id in nuplan_map.ids_within(layer, point, radius):
      row = rows.get(str(object_id))
      if row is not None:
        line = shapely.get_coordinates(baselines.geometries[row])[:, :2]
        yield BEV_CENTERLINE, global_to_local_points(line, ego_pose), True


def _box_polygons(annotations: Annotations | None, names: Sequence[str]) -> np.ndarray:
  """(N, 4, 2) ego-frame corners of the boxes of the classes `names`."""
  b = _boxes_of(annotations, names)  # (N, 7) x, y, z, length, width, height, yaw
  return box_corners(b[:, 0], b[:, 1], b[:, 6], b[:, 3], b[:, 4])


OBJECT_CLASSES = (
  (STATIC_OBJECT_NAMES, BEV_STATIC_OBJECT),
  (VEHICLE_NAMES, BEV_VEHICLE),
  (PEDESTRIAN_NAMES, BEV_PEDESTRIAN),
)
"""Box classes of the BEV labels, in drawing order."""


def bev_semantic_map(
  nuplan_map: Any,
  ego_pose: np.ndarray,
  annotations: Annotations | None,
  settings: FeatureSettings,
) -> np.ndarray:
  """TransFuser's BEV semantic labels around the ego.

  Map objects within `map_radius` of the ego (nuPlan's proximal query) are drawn in the ego
  frame: road (lane and intersection polygons, exteriors filled), walkways, centerlines (the
  baseline paths of lanes and lane connectors, 2 cells wide); then the boxes of static objects,
  vehicles and pedestrians, filled. Later classes overwrite earlier ones.

  Args:
    nuplan_map: the scene's `NuplanMap`.
    ego_pose: (3,) global rear-axle pose (x, y, yaw) of the current frame.
    annotations: the current frame's boxes (ego frame), or None.
    settings: BEV size, cell size and map radius.

  Returns:
    (Hb, Wb) uint8 class per cell.
  """
  canvas = BevCanvas(settings.bev_size, settings.bev_pixel_size)
  for label, xy, is_line in _map_shapes(nuplan_map, ego_pose, settings.map_radius):
    if is_line:
      canvas.line(xy, label, CENTERLINE_WIDTH_PX)
    else:
      canvas.fill(xy, label)
  for names, label in OBJECT_CLASSES:
    for corners in _box_polygons(annotations, names):
      canvas.fill(corners, label)
  return canvas.labels()


def _raster_radius(settings: FeatureSettings) -> float:
  """Radius of the map query that covers every raster cell."""
  hr, wr = settings.raster_size
  p = settings.raster_pixel_size
  far_x = max(abs(settings.raster_x_min), abs(settings.raster_x_min + hr * p))
  return math.hypot(far_x, wr * p / 2) + p


def bev_raster(
  scene: Scene, nuplan_map: Any, frame_index: int, settings: FeatureSettings
) -> np.ndarray:
  """Ground-truth BEV raster of one frame (privileged perception, `perception="bev_raster"`).

  Everything is drawn in frame `frame_index`'s ego frame on a grid of `raster_size` cells of
  `raster_pixel_size` metres whose first row lies at x = `raster_x_min` (columns centred on
  y = 0, left positive), one channel per `RASTER_CHANNELS` entry: the map as the BEV labels draw
  it; the vehicle and pedestrian boxes of the frame; those of the frame `history_offset` frames
  before it (the frame itself where the scene starts later), moved into this frame's
  coordinates through the global poses; and the lane-connector polygons whose light is red, or
  controlled and not red.

  Args:
    scene: the scene.
    frame_index: index into `scene.frames`.
    nuplan_map: its map.
    settings: the raster geometry and `history_offset`.

  Returns:
    (Hr, Wr, C) uint8 in {0, 1}.
  """
  frame = scene.frames[frame_index]
  pose = frame.ego_pose
  size, p, x0 = settings.raster_size, settings.raster_pixel_size, settings.raster_x_min
  canvases = {name: BevCanvas(size, p, x0) for name in RASTER_CHANNELS}
  by_label = {BEV_ROAD: "road", BEV_WALKWAY: "walkway", BEV_CENTERLINE: "centerline"}
  for label, xy, is_line in _map_shapes(nuplan_map, pose, _raster_radius(settings)):
    canvas = canvases[by_label[label]]
    if is_line:
      canvas.line(xy, 1, CENTERLINE_WIDTH_PX)
    else:
      canvas.fill(xy, 1)
  before = scene.frames[max(frame_index - settings.history_offset, 0)]
  for names, channel in (
    (STATIC_OBJECT_NAMES, "static_object"),
    (VEHICLE_NAMES, "vehicle"),
    (PEDESTRIAN_NAMES, "pedestrian"),
  ):
    for corners in _box_polygons(frame.annotations, names):
      canvases[channel].fill(corners, 1)
  for names, channel in (
    (VEHICLE_NAMES, "vehicle_before"),
    (PEDESTRIAN_NAMES, "pedestrian_before"),
  ):
    for corners in _box_polygons(before.annotations, names):
      moved = global_to_local_points(local_to_global_points(corners, before.ego_pose), pose)
      canvases[channel].fill(moved, 1)
  lights = frame.traffic_lights
  polygons = nuplan_map.lane_connector_polygons(lights.lane_connector_ids.tolist())
  red = set(lights.red_ids())
  for connector_id, polygon in polygons.items():
    channel = "red_light" if connector_id in red else "green_light"
    for ring in _exteriors(polygon):
      canvases[channel].fill(global_to_local_points(ring, pose), 1)
  return np.stack([canvases[name].labels() for name in RASTER_CHANNELS], axis=-1)


def agent_targets(
  annotations: Annotations | None, settings: FeatureSettings
) -> tuple[np.ndarray, np.ndarray]:
  """TransFuser's agent targets: the A nearest vehicles within `agent_range` (|x| and |y|).

  Args:
    annotations: the current frame's boxes (ego frame), or None.
    settings: A and the range.

  Returns:
    ((A, 5) float32 (x, y, heading, length, width), nearest first; (A,) bool filled rows).
  """
  a = settings.num_agents
  states = np.zeros((a, 5), np.float32)
  labels = np.zeros((a,), bool)
  boxes = _boxes_of(annotations, VEHICLE_NAMES)
  r = settings.agent_range
  boxes = boxes[(np.abs(boxes[:, 0]) <= r) & (np.abs(boxes[:, 1]) <= r)]
  order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[:a]
  boxes = boxes[order]
  states[: len(boxes)] = boxes[:, [0, 1, 6, 3, 4]]
  labels[: len(boxes)] = True
  return states, labels


# ---------------------------------------------------------------------------------------------
# All features of a scene


def compute_features(scene: Scene, nuplan_map: Any, settings: FeatureSettings) -> dict:
  """Inputs and targets of one scene.

  Args:
    scene: the scene (loaded with sensors for `perception="camera"`).
    nuplan_map: its `NuplanMap` (`maps.get_map(scene.metadata.map_name)`).
    settings: the feature settings.

  Returns:
    Dict with `token` (str) and the `FEATURE_KEYS` arrays described in the module docstring.

  Raises:
    SensorFileError: an image of the current or previous frame is missing or broken (the
      future frame's images only clear `has_future`).
    ValueError: the scene has too few history frames for `history_offset`.
  """
  current = scene.metadata.num_history_frames - 1
  previous = current - settings.history_offset
  if previous < 0:
    raise ValueError(
      f"scene {scene.token} has {scene.metadata.num_history_frames} history frames; the second "
      f"input frame needs at least {settings.history_offset + 1}: load the split with more "
      "num_history_frames"
    )
  future_index = current + settings.future_frame_offset
  if settings.perception == "bev_raster":
    images = bev_raster(scene, nuplan_map, current, settings)[None, None]
    has_future = future_index < len(scene.frames)
    future = np.zeros((1, *settings.raster_size, len(RASTER_CHANNELS)), np.uint8)
    if has_future:
      future = bev_raster(scene, nuplan_map, future_index, settings)[None]
  else:
    images, future, has_future = _camera_inputs(scene, current, previous, future_index, settings)
  trajectory, has_trajectory = trajectory_target(scene, settings.num_poses)
  frame = scene.current_frame
  agent_states, agent_labels = agent_targets(frame.annotations, settings)
  return {
    "token": scene.token,
    "images": images,
    "status": status_feature(scene),
    "ego_motion": ego_motion(scene),
    "trajectory": trajectory,
    "has_trajectory": np.bool_(has_trajectory),
    "bev_labels": bev_semantic_map(nuplan_map, frame.ego_pose, frame.annotations, settings),
    "future_images": future,
    "has_future": np.bool_(has_future),
    "agent_states": agent_states,
    "agent_labels": agent_labels,
  }


def _camera_inputs(
  scene: Scene, current: int, previous: int, future_index: int, settings: FeatureSettings
) -> tuple[np.ndarray, np.ndarray, bool]:
  """(images (2, V, H, W, 3), future_images (V, H, W, 3), has_future) from the cameras."""
  now = frame_panoramas(scene, current, settings)
  try:
    before = frame_panoramas(scene, previous, settings)
  except SensorFileError:
    if not settings.allow_missing_history:
      raise
    before = now
  h, w = settings.image_size
  future = np.zeros((2, h, w, 3), np.uint8)
  has_future = False
  if future_index < len(scene.frames):
    try:
      future = frame_panoramas(scene, future_index, settings)
      has_future = True
    except SensorFileError:
      pass
  return np.stack([now, before]), future, has_future
