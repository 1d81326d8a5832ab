"""Per-token metric cache as compact arrays, saved and loaded as .npz.

One `MetricCache` holds everything the PDM scorer needs for one token, in global coordinates,
with no shapely objects: scoring reads only these arrays.

Shapes: T observation steps at 0.1 s (41 for v2, 51 for v1), A agents, NL lane polygons,
ND drivable-area polygons, R red-light connector polygons, E padded edges, C centerline vertices,
H x W x K raster words (see `geometry.PolygonRaster`).
"""

from __future__ import annotations

import dataclasses
import os
import zipfile

import numpy as np

from drivefuture_jax.metrics.pdm import geometry

# Object classes (OpenScene `gt_names`); the first four are NAVSIM's AGENT_TYPES (penalty 0).
OBJECT_CLASSES = (
  "vehicle",
  "pedestrian",
  "bicycle",
  "ego",
  "traffic_cone",
  "barrier",
  "czone_sign",
  "generic_object",
)
NUM_AGENT_CLASSES = 4

# Kinds of drivable-area polygons.
DRIVABLE_KINDS = ("roadblock", "roadblock_connector", "intersection", "carpark", "drivable_area")
INTERSECTION_KIND = DRIVABLE_KINDS.index("intersection")

SCENE_ORIGINAL = 0
SCENE_SYNTHETIC = 1


@dataclasses.dataclass(frozen=True)
class MetricCache:
  """Arrays for scoring the trajectories of one token.

  Attributes:
    token: scene token (16 hex characters; 17 for synthetic scenes).
    log_name: log the token comes from.
    version: "v1" (5 s observation) or "v2" (4 s).
    scene_type: SCENE_ORIGINAL or SCENE_SYNTHETIC.
    timestamp_us: timestamp of the current frame (for two-frame comfort pairing).
    ego_state: (11,) global initial ego state (`simulation.StateIndex`).
    human_future: (8, 3) logged future poses, local rear-axle frame; NaN when absent.
    human_past_states: (14, 11) global ego states at -1.5 ... -0.2 s (history comfort); may be
      (0, 11) when there is no history.
    pdm_closed_poses: (T_ref, 3) global PDM-Closed reference poses at 0.1 s, index 0 = t 0.
    agent_boxes: (T, A, 5) global (x, y, heading, length, width) at 0.1 s.
    agent_velocity: (T, A, 2) global velocity.
    agent_valid: (T, A) bool, agent present at the step.
    agent_class: (A,) int8 index into OBJECT_CLASSES.
    agent_track_ids: (A,) track tokens.
    lanes: LANE and LANE_CONNECTOR polygons.
    lane_on_route: (NL,) bool, polygon belongs to a route roadblock (connector).
    lane_ids: (NL,) map ids.
    drivable: ROADBLOCK, ROADBLOCK_CONNECTOR, INTERSECTION, CARPARK_AREA polygons.
    drivable_kind: (ND,) int8 index into DRIVABLE_KINDS.
    red_light_edges: (R, E, 4) edges of on-route lane connectors that show red at some step.
    red_light_active: (T, R) bool, connector r is red at step t.
    red_light_ids: (R,) lane-connector ids.
    centerline: (C, 2) PDM centerline polyline.
    agent_valid_raw: (T, A) presence before log replay drops the agents overlapping the ego at
      t = 0 (reactive traffic keeps them).
    idm_mode, idm_path, idm_path_length, idm_progress, idm_speed, idm_target_velocity, idm_box,
      idm_parked: reactive-traffic initial states (see `reactive.idm_arrays`); None in caches
      built without them.
  """

  token: str
  log_name: str
  version: str
  scene_type: int
  timestamp_us: int
  ego_state: np.ndarray
  human_future: np.ndarray
  human_past_states: np.ndarray
  pdm_closed_poses: np.ndarray
  agent_boxes: np.ndarray
  agent_velocity: np.ndarray
  agent_valid: np.ndarray
  agent_class: np.ndarray
  agent_track_ids: np.ndarray
  lanes: geometry.PolygonRaster
  lane_on_route: np.ndarray
  lane_ids: np.ndarray
  drivable: geometry.PolygonRaster
  drivable_kind: np.ndarray
  red_light_edges: np.ndarray
  red_light_active: np.ndarray
  red_light_ids: np.ndarray
  centerline: np.ndarray
  agent_valid_raw: np.ndarray | None = None
  idm_mode: np.ndarray | None = None
  idm_path: np.ndarray | None = None
  idm_path_length: np.ndarray | None = None
  idm_progress: np.ndarray | None = None
  idm_speed: np.ndarray | None = None
  idm_target_velocity: np.ndarray | None = None
  idm_box: np.ndarray | None = None
  idm_parked: np.ndarray | None = None

  @property
  def num_steps(self) -> int:
    return self.agent_boxes.shape[0]

  @property
  def has_human(self) -> bool:
    return bool(np.all(np.isfinite(self.human_future)))

  def validate(self) -> None:
    """Asserts shapes and dtypes."""
    t, a = self.agent_boxes.shape[:2]
    assert self.version in ("v1", "v2"), self.version
    assert t == (51 if self.version == "v1" else 41), (self.version, t)
    assert self.ego_state.shape == (11,), self.ego_state.shape
    assert self.human_future.shape == (8, 3), self.human_future.shape
    assert self.human_past_states.ndim == 2 and self.human_past_states.shape[1] == 11
    assert self.pdm_closed_poses.ndim == 2 and self.pdm_closed_poses.shape[1] == 3
    assert self.pdm_closed_poses.shape[0] >= 41, self.pdm_closed_poses.shape
    assert self.agent_boxes.shape == (t, a, 5), self.agent_boxes.shape
    assert self.agent_velocity.shape == (t, a, 2), self.agent_velocity.shape
    assert self.agent_valid.shape == (t, a) and self.agent_valid.dtype == bool
    assert self.agent_class.shape == (a,), self.agent_class.shape
    assert self.agent_track_ids.shape == (a,), self.agent_track_ids.shape
    self.lanes.validate()
    self.drivable.validate()
    assert self.lane_on_route.shape == (self.lanes.num_polygons,)
    assert self.lane_ids.shape == (self.lanes.num_polygons,)
    assert self.drivable_kind.shape == (self.drivable.num_polygons,)
    r = self.red_light_edges.shape[0]
    assert self.red_light_edges.ndim == 3 and self.red_light_edges.shape[-1] == 4
    assert self.red_light_active.shape == (t, r), self.red_light_active.shape
    assert self.red_light_ids.shape == (r,)
    assert self.centerline.ndim == 2 and self.centerline.shape[1] == 2
    assert self.centerline.shape[0] >= 2, "centerline needs at least two vertices"


REACTIVE_FIELDS = (
  "agent_valid_raw",
  "idm_mode",
  "idm_path",
  "idm_path_length",
  "idm_progress",
  "idm_speed",
  "idm_target_velocity",
  "idm_box",
  "idm_parked",
)
_SCALARS = ("token", "log_name", "version", "scene_type", "timestamp_us")
_RASTERS = ("lanes", "drivable")
_RASTER_FIELDS = ("edges", "bbox", "origin", "resolution")
_RASTER_BITS = ("interior", "boundary")
"""The bit rasters, stored sparse: `.shape`, `.index` (flat indices of the non-zero words,
uint32) and `.bits` (those words). Few cells of a map raster hold any polygon, so the dense
words are 1.3 MB each and cost most of a load's time to decompress."""

CACHE_FORMAT = 4
"""Version of what a cache holds; caches of another format are rebuilt (`cache_format`).

1: caches without a format stamp. 2: NAVSIM's observation rules (tracks interpolated across
gaps, single sightings repeated for every class, v1 keeps agents overlapping the ego at t = 0),
PDM-Closed scored against its own observation, reactive paths as nuPlan builds them.
3: PDM-Closed as NAVSIM's `PDMGenerator` builds it, 51 poses (5 s), NAVSIM's LQR fit.
4: the same contents, the map rasters' bit words stored sparse (loads 3x faster).
"""


def cache_format(path: str | os.PathLike) -> int:
  """The format stamp of a cache file (1 when it has none), reading only that entry."""
  with np.load(path, allow_pickle=False) as data:
    return int(data["format"]) if "format" in data.files else 1


def save_metric_cache(cache: MetricCache, path: str | os.PathLike) -> None:
  """Writes a cache to a compressed .npz (atomically, via a temporary file).

  Args:
    cache: the cache.
    path: destination file, conventionally `<root>/<log_name>/<token>.npz`.
  """
  arrays = {"format": np.asarray(CACHE_FORMAT)}
  for f in dataclasses.fields(cache):
    value = getattr(cache, f.name)
    if value is None:
      continue
    if f.name in _RASTERS:
      for rf in _RASTER_FIELDS:
        arrays[f"{f.name}.{rf}"] = np.asarray(getattr(value, rf))
      for rf in _RASTER_BITS:
        words = np.asarray(getattr(value, rf))
        index = np.flatnonzero(words)
        arrays[f"{f.name}.{rf}.shape"] = np.asarray(words.shape, np.int64)
        arrays[f"{f.name}.{rf}.index"] = index.astype(np.uint32)
        arrays[f"{f.name}.{rf}.bits"] = words.reshape(-1)[index]
    else:
      arrays[f.name] = np.asarray(value)
  path = os.fspath(path)
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez_compressed(tmp, **arrays)
  os.replace(tmp, path)


def load_metric_cache(path: str | os.PathLike) -> MetricCache:
  """Reads a cache written by `save_metric_cache`.

  Raises:
    ValueError: naming the file when it is not a metric cache (rebuild it).
  """
  try:
    with np.load(path, allow_pickle=False) as data:
      values = {k: data[k] for k in data.files}
  except (OSError, zipfile.BadZipFile, ValueError) as e:
    raise ValueError(f"{path}: not a readable metric cache ({e}); delete it and rebuild") from e
  found = int(values["format"]) if "format" in values else 1
  if found != CACHE_FORMAT:
    raise ValueError(
      f"{path}: metric cache of format {found}, this version reads format {CACHE_FORMAT}; "
      "rebuild it (evaluate.py and build_metric_caches rebuild stale caches themselves)"
    )
  kwargs = {}
  try:
    for f in dataclasses.fields(MetricCache):
      if f.name in _RASTERS:
        r = {rf: values[f"{f.name}.{rf}"] for rf in _RASTER_FIELDS}
        r["resolution"] = float(r["resolution"])
        for rf in _RASTER_BITS:
          name = f"{f.name}.{rf}"
          words = np.zeros(tuple(int(n) for n in values[f"{name}.shape"]), np.uint64)
          words.reshape(-1)[values[f"{name}.index"]] = values[f"{name}.bits"]
          r[rf] = words
        kwargs[f.name] = geometry.PolygonRaster(**r)
      elif f.name in REACTIVE_FIELDS:
        kwargs[f.name] = values.get(f.name)
      elif f.name in _SCALARS:
        v = values[f.name]
        kwargs[f.name] = v.item() if v.dtype.kind not in "U" else str(v)
      else:
        kwargs[f.name] = values[f.name]
  except KeyError as e:
    raise ValueError(f"{path}: metric cache lacks field {e}; rebuild it with this version") from e
  except (IndexError, ValueError) as e:  # sparse raster words that do not fit their shape
    raise ValueError(f"{path}: not a readable metric cache ({e}); delete it and rebuild") from e
  kwargs["scene_type"] = int(kwargs["scene_type"])
  kwargs["timestamp_us"] = int(kwargs["timestamp_us"])
  return MetricCache(**kwargs)
