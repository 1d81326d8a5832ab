"""Builds `MetricCache`s from plain scene arrays and shapely map geometry.

`SceneInputs` is the builder's input: ego poses and dynamics at 2 Hz, agents per 2 Hz frame,
map polygons near the ego, the route and traffic-light states. An adapter from the NAVSIM log and
map readers only has to fill it. The builder interpolates agents to 10 Hz, rasterises the map
polygons, collects red on-route connectors, derives the centerline and runs PDM-Closed.

Shapes: F 2 Hz frames (index `current` is t = 0), N objects per frame, C centerline vertices.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drivefuture_jax.geometry import box_corners, global_to_local, normalize_angle, principal_value
from drivefuture_jax.metrics.pdm import (
  geometry,
  metric_cache,
  pdm_closed,
  reactive,
  scorer,
  simulation,
)
from drivefuture_jax.metrics.pdm.metric_cache import (
  DRIVABLE_KINDS,
  OBJECT_CLASSES,
  SCENE_ORIGINAL,
  SCENE_SYNTHETIC,
  MetricCache,
)
from drivefuture_jax.metrics.pdm.submetrics import ego_coords


@dataclasses.dataclass(frozen=True)
class AgentFrame:
  """Objects of one 2 Hz frame in global coordinates.

  Attributes:
    boxes: (N, 5) x, y, heading, length, width.
    velocity: (N, 2) global velocity.
    track_ids: (N,) track tokens.
    names: (N,) class names (OBJECT_CLASSES).
  """

  boxes: np.ndarray
  velocity: np.ndarray
  track_ids: np.ndarray
  names: np.ndarray


@dataclasses.dataclass(frozen=True)
class MapPolygon:
  """One map polygon: id, layer kind, shapely polygon and (for lanes) its roadblock id."""

  id: str
  kind: str  # "lane", "lane_connector" or one of DRIVABLE_KINDS
  polygon: object
  roadblock_id: str | None = None


@dataclasses.dataclass(frozen=True)
class SceneInputs:
  """Everything the builder needs for one token.

  Attributes:
    token, log_name, timestamp_us: identifiers of the current frame.
    ego_poses: (F, 3) global rear-axle poses at 2 Hz.
    ego_velocity: (F, 2) rear-axle velocity in the ego frame; ego_acceleration: (F, 2).
    current: index of the current frame in the F frames (3 with 4 history frames).
    agents: F AgentFrame entries (frames past the available future may be missing).
    map_polygons: polygons near the ego (lanes, lane connectors, drivable layers).
    route_roadblock_ids: route roadblock and roadblock-connector ids.
    traffic_lights: per frame from `current` on, a list of (lane_connector_id, is_red).
    centerline: (C, 2) route centerline polyline.
    speed_limit: speed limit of the current lane in m/s, or None.
    scene_type: SCENE_ORIGINAL or SCENE_SYNTHETIC.
    lane_paths: lane / lane-connector id -> (M, 3) baseline path, for reactive traffic.
    lane_speed_limits: lane / lane-connector id -> speed limit in m/s or None.
  """

  token: str
  log_name: str
  timestamp_us: int
  ego_poses: np.ndarray
  ego_velocity: np.ndarray
  ego_acceleration: np.ndarray
  current: int
  agents: list
  map_polygons: list
  route_roadblock_ids: frozenset
  traffic_lights: list
  centerline: np.ndarray
  speed_limit: float | None = None
  scene_type: int = SCENE_ORIGINAL
  lane_paths: dict | None = None
  lane_speed_limits: dict | None = None


def _shapely_rings(poly) -> np.ndarray:
  """Exterior and interior rings of a (multi)polygon, NaN separated: (n, 2)."""
  geoms = getattr(poly, "geoms", [poly])
  parts = []
  for g in geoms:
    parts.append(np.asarray(g.exterior.coords))
    for ring in g.interiors:
      parts.append(np.full((1, 2), np.nan))
      parts.append(np.asarray(ring.coords))
    parts.append(np.full((1, 2), np.nan))
  return np.concatenate(parts[:-1]) if parts else np.zeros((0, 2))


def _raster(polygons, origin, size, resolution):
  rings = [_shapely_rings(p.polygon) for p in polygons]
  edges, bbox = geometry.pad_polygons(rings)
  if len(rings) == 0:
    edges, bbox = np.zeros((0, 1, 4)), np.zeros((0, 4))
  return geometry.rasterize_polygons(edges, bbox, origin=origin, size=size, resolution=resolution)


def interp_columns(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
  """`np.interp` of every column of `fp` at once, with numpy's arithmetic (bit for bit).

  Args:
    x: (M,) query points; xp: (K,) increasing knots; fp: (K, ...) values at the knots.

  Returns:
    (M, ...) values: fp[j] at a knot or beyond the last, slope * (x - xp[j]) + fp[j] inside
    (the slope from the knots on both sides), fp[0] before the first knot.
  """
  j = np.searchsorted(xp, x, side="right") - 1
  lo = np.clip(j, 0, len(xp) - 1)
  hi = np.minimum(lo + 1, len(xp) - 1)
  shape = (len(x),) + (1,) * (fp.ndim - 1)
  with np.errstate(invalid="ignore", divide="ignore"):
    slope = (fp[hi] - fp[lo]) / (xp[hi] - xp[lo]).reshape(shape)
    out = slope * (x - xp[lo]).reshape(shape) + fp[lo]
    # numpy retries from the right knot where the left one gives NaN (infinite values).
    retry = slope * (x - xp[hi]).reshape(shape) + fp[hi]
  out = np.where(np.isnan(out), retry, out)
  exact = ((j < 0) | (j >= len(xp) - 1) | (xp[lo] == x)).reshape(shape)
  return np.where(exact, fp[lo], out)


def interpolate_agents(frames: list, num_steps: int):
  """Interpolates 2 Hz agent frames to 10 Hz per track (NAVSIM `_interpolate_gt_observation`).

  Only the frames inside the horizon are read (9 for 4 s, 11 for 5 s). Each track is linearly
  interpolated over the frames it appears in, gaps included, with its headings unwrapped, and
  is present at the steps between its first and last sighting (`arange * 0.1` against
  `arange * 0.5`, as NAVSIM compares them). A track seen in a single frame has no interval: it
  is repeated as first seen at every step, before it appears too. Non-agents carry no velocity.

  Args:
    frames: AgentFrame per 2 Hz frame from t = 0.
    num_steps: output steps at 0.1 s.

  Returns:
    boxes (T, A, 5), velocity (T, A, 2), valid (T, A), class (A,), track ids (A,).
  """
  frames = frames[: (num_steps - 1) // 5 + 1]
  ids, cls = [], []
  index = {}
  for f in frames:
    for tid, name in zip(f.track_ids, f.names, strict=True):
      if tid not in index:
        index[tid] = len(ids)
        ids.append(tid)
        cls.append(
          OBJECT_CLASSES.index(name) if name in OBJECT_CLASSES else len(OBJECT_CLASSES) - 1
        )
  a = len(ids)
  nf = len(frames)
  kb = np.zeros((nf, a, 5))
  kv = np.zeros((nf, a, 2))
  kp = np.zeros((nf, a), dtype=bool)
  for i, f in enumerate(frames):
    j = np.array([index[t] for t in f.track_ids], dtype=np.int64)
    if len(j):
      kb[i, j] = f.boxes
      kv[i, j] = f.velocity
      kp[i, j] = True
  is_agent = np.asarray(cls, dtype=np.int64) < metric_cache.NUM_AGENT_CLASSES
  kv[:, ~is_agent] = 0.0
  frame_s = np.arange(nf, dtype=np.float64) * 0.5
  step_s = np.arange(num_steps, dtype=np.float64) * 0.1
  boxes = np.zeros((num_steps, a, 5))
  vel = np.zeros((num_steps, a, 2))
  valid = np.zeros((num_steps, a), dtype=bool)
  if a:
    boxes[:, :, 3:] = kb[kp.argmax(axis=0), np.arange(a), 3:]  # the first sighting's size
  # Tracks seen in the same frames share their interpolation: one call per sighting pattern.
  patterns, group = np.unique(kp.T, axis=0, return_inverse=True)
  for g, seen_mask in enumerate(patterns):
    cols = np.flatnonzero(group.reshape(-1) == g)
    seen = np.flatnonzero(seen_mask)
    b, v = kb[seen][:, cols], kv[seen][:, cols]  # (F, G, 5), (F, G, 2)
    if len(seen) == 1:
      boxes[:, cols, :3] = b[0, :, :3]
      vel[:, cols] = v[0]
      valid[:, cols] = True
      continue
    times = frame_s[seen]
    inside = (times[0] <= step_s) & (step_s <= times[-1])
    values = np.concatenate([b[..., :2], np.unwrap(b[..., 2:3], axis=0), v], axis=-1)
    out = interp_columns(step_s[inside], times, values)  # (T_in, G, 5)
    out[..., 2] = normalize_angle(out[..., 2])
    boxes[np.ix_(inside, cols, [0, 1, 2])] = out[..., :3]
    vel[np.ix_(inside, cols, [0, 1])] = out[..., 3:]
    valid[:, cols] = inside[:, None]
  return boxes, vel, valid, np.asarray(cls, dtype=np.int8), np.asarray(ids, dtype=str)


def _ego_state(inputs: SceneInputs) -> np.ndarray:
  c = inputs.current
  s = np.zeros(11)
  s[:3] = inputs.ego_poses[c]
  s[3:5] = inputs.ego_velocity[c]
  s[5:7] = inputs.ego_acceleration[c]
  return s


def _past_states(inputs: SceneInputs) -> np.ndarray:
  """Ego states at -1.5 ... -0.2 s (14 at 0.1 s) from the 2 Hz history."""
  c = inputs.current
  if c < 3:
    return np.zeros((0, 11))
  poses = inputs.ego_poses[c - 3 : c + 1]
  t_key = np.arange(4) * 0.5
  t = np.arange(14) * 0.1
  h = np.unwrap(poses[:, 2])
  out = np.zeros((14, 11))
  out[:, 0] = np.interp(t, t_key, poses[:, 0])
  out[:, 1] = np.interp(t, t_key, poses[:, 1])
  out[:, 2] = principal_value(np.interp(t, t_key, h))
  for k, src in ((3, inputs.ego_velocity), (5, inputs.ego_acceleration)):
    seg = src[c - 3 : c + 1]
    out[:, k] = np.interp(t, t_key, seg[:, 0])
    out[:, k + 1] = np.interp(t, t_key, seg[:, 1])
  return out


def _human_future(inputs: SceneInputs) -> np.ndarray:
  """(8, 3) logged future in the current frame; NaN for stage-2 scenes (NAVSIM keeps none)."""
  c = inputs.current
  fut = inputs.ego_poses[c + 1 : c + 9]
  if len(fut) < 8 or inputs.scene_type == SCENE_SYNTHETIC:
    return np.full((8, 3), np.nan)
  return global_to_local(fut, inputs.ego_poses[c])


def build_metric_cache(
  inputs: SceneInputs,
  *,
  version: str = "v2",
  radius: float = 100.0,
  resolution: float = 0.5,
) -> MetricCache:
  """Builds the metric cache of one token.

  Args:
    inputs: scene arrays and geometry.
    version: "v2" (4 s observation, 41 steps) or "v1" (5 s, 51 steps).
    radius: half-size of the map raster square around the ego (m).
    resolution: raster cell size (m); results are exact at any resolution.

  Returns:
    The cache.
  """
  if version not in ("v1", "v2"):
    raise ValueError(f"version must be v1 or v2, got {version!r}")
  num_steps = 51 if version == "v1" else 41
  ego_state = _ego_state(inputs)
  frames = inputs.agents[inputs.current :]
  boxes, vel, valid, cls, ids = interpolate_agents(frames, num_steps)
  valid_raw = valid.copy()
  # Tracks in the current frame itself (single-frame tracks seen later are repeated from t = 0
  # in the observation but are not in the log at t = 0): PDM-Closed and the reactive traffic
  # start from these.
  present0 = np.isin(ids, np.asarray(frames[0].track_ids, dtype=str)) if frames else valid[0]
  overlap0 = np.zeros_like(present0)
  if boxes.shape[1]:
    ego_box = ego_coords(ego_state[None])[0, :4]
    overlap0 = geometry.boxes_intersect(ego_box[None], box_corners(*boxes[0].T)) & valid[0]
  # v2's log-replay traffic drops agents that overlap the ego at t = 0; v1.1 scores against the
  # cached observation as it is (`update_detections_tracks` keeps no collided tracks).
  if version == "v2":
    valid[:, overlap0] = False

  origin = ego_state[:2] - radius
  n_cells = int(np.ceil(2 * radius / resolution))
  size = (n_cells, n_cells)
  lanes = [p for p in inputs.map_polygons if p.kind in ("lane", "lane_connector")]
  drv = [p for p in inputs.map_polygons if p.kind in DRIVABLE_KINDS]
  lane_raster = _raster(lanes, origin, size, resolution)
  drv_raster = _raster(drv, origin, size, resolution)
  route = inputs.route_roadblock_ids
  on_route = np.array([p.roadblock_id in route for p in lanes], dtype=bool)

  # Red lights: on-route lane connectors with a red status, 2 Hz statuses repeated 5x.
  by_id = {p.id: p for p in lanes if p.kind == "lane_connector"}
  red_ids = []
  status = []
  for frame_lights in inputs.traffic_lights:
    status.append({str(cid) for cid, red in frame_lights if red})
  for i in sorted(set().union(*status) if status else set()):
    if i in by_id and by_id[i].roadblock_id in route:
      red_ids.append(i)
  red_active = np.zeros((num_steps, len(red_ids)), dtype=bool)
  for t in range(num_steps):
    f = t // 5
    if f < len(status):
      red_active[t] = [r in status[f] for r in red_ids]
  red_edges, _ = geometry.pad_polygons([_shapely_rings(by_id[i].polygon) for i in red_ids])
  if not red_ids:
    red_edges = np.zeros((0, 1, 4))

  centerline_poses = np.asarray(inputs.centerline, dtype=np.float64)
  centerline = np.ascontiguousarray(centerline_poses[:, :2])
  order_now = {str(cid): k for k, (cid, _) in enumerate(inputs.traffic_lights[0])} if status else {}
  kwargs = dict(
    token=inputs.token,
    log_name=inputs.log_name,
    version=version,
    scene_type=int(inputs.scene_type),
    timestamp_us=int(inputs.timestamp_us),
    ego_state=ego_state,
    human_future=_human_future(inputs),
    human_past_states=_past_states(inputs),
    agent_boxes=boxes,
    agent_velocity=vel,
    agent_valid=valid,
    agent_class=cls,
    agent_track_ids=ids,
    lanes=lane_raster,
    lane_on_route=on_route,
    lane_ids=np.asarray([p.id for p in lanes], dtype=str),
    drivable=drv_raster,
    drivable_kind=np.asarray([DRIVABLE_KINDS.index(p.kind) for p in drv], dtype=np.int8),
    red_light_edges=red_edges,
    red_light_active=red_active,
    red_light_ids=np.asarray(red_ids, dtype=str),
    centerline=centerline,
    agent_valid_raw=valid_raw,
    **_idm_arrays(inputs, ego_state, boxes, vel, present0, cls),
  )
  # PDM-Closed: its IDM proposals scored against its own observation, the best one extended.
  red_now = [(i, by_id[i].polygon) for i in red_ids if status and i in status[0]]
  red_now.sort(key=lambda item: order_now.get(item[0], len(order_now)))
  observation = pdm_closed.closed_loop_observation(
    ego_state, boxes[0], vel[0], cls, present0, red_now
  )
  generator = pdm_closed.PDMClosedGenerator(
    centerline_poses, ego_state, observation, speed_limit=inputs.speed_limit
  )
  proposals = generator.proposals()
  draft = MetricCache(pdm_closed_poses=proposals[0], **kwargs)
  best = _select_pdm_closed(pdm_closed_observation(draft, observation), proposals)
  cache = MetricCache(pdm_closed_poses=generator.trajectory(best), **kwargs)
  cache.validate()
  return cache


def _idm_arrays(inputs, ego_state, boxes, vel, present0, cls) -> dict:
  """Reactive-traffic arrays from the lanes near the ego (`reactive.idm_arrays`)."""
  lanes = [p for p in inputs.map_polygons if p.kind in ("lane", "lane_connector")]
  inter = [p.polygon for p in inputs.map_polygons if p.kind == "intersection"]
  return reactive.idm_arrays(
    boxes[0],
    vel[0],
    present0,
    cls == OBJECT_CLASSES.index("vehicle"),
    ego_state,
    lanes,
    inter,
    inputs.lane_paths or {},
    inputs.lane_speed_limits or {},
  )


def pdm_closed_observation(
  cache: MetricCache, observation: pdm_closed.ClosedLoopObservation
) -> MetricCache:
  """The cache with PDM-Closed's own observation in place of the logged future.

  PDM-Closed sees only the current frame (`pdm_closed.closed_loop_observation`): its objects move
  on at constant speed along their heading, re-sampled every 0.2 s and held in between; red
  lights stay as they are now. The objects the ego overlaps at t = 0 are left out: NAVSIM's
  scorer starts every proposal with them as already collided (no NC, no TTC).

  Args:
    cache: the metric cache (its t = 0 boxes and velocities).
    observation: PDM-Closed's observation of the same frame.
  """
  t = cache.agent_boxes.shape[0]
  box0, vel0 = cache.agent_boxes[0], cache.agent_velocity[0]
  is_object = observation.agent_index >= 0
  idx = observation.agent_index[is_object]
  keep = np.zeros(box0.shape[0], dtype=bool)
  keep[idx[~observation.collided[is_object]]] = True
  dxy = np.zeros((box0.shape[0], 2))
  dxy[idx] = observation.dxy[is_object]
  held_s = (np.arange(t) // observation.sample_res * observation.sample_res * 0.1)[:, None, None]
  boxes = np.broadcast_to(box0, (t,) + box0.shape).copy()
  boxes[..., :2] += held_s * dxy
  moving = cache.agent_class < metric_cache.NUM_AGENT_CLASSES
  vel0 = np.where(moving[:, None], vel0, 0.0)
  return dataclasses.replace(
    cache,
    agent_boxes=boxes,
    agent_velocity=np.broadcast_to(vel0, (t,) + vel0.shape).copy(),
    agent_valid=np.broadcast_to(keep, (t,) + keep.shape).copy(),
    red_light_active=np.broadcast_to(cache.red_light_active[:1], cache.red_light_active.shape),
  )


def _select_pdm_closed(cache: MetricCache, proposals: np.ndarray) -> int:
  """Index of the best IDM proposal under the default PDM scorer of the cache's version.

  NAVSIM's PDM-Closed scores its 15 proposals against its own observation (see
  `pdm_closed_observation`) with a default-config scorer: no human filter, HC = 1, EP
  normalised over the proposals, EC left out.
  """
  ref = proposals[:, :41]
  states = simulation.simulate(ref, np.broadcast_to(cache.ego_state, (len(ref), 11)))
  cfg = scorer.ScorerConfig(version=cache.version, human_filter="off")
  m = scorer._score_rows(states, cache, cfg, history_rows=np.zeros(len(ref), dtype=bool))
  masked = m["raw_progress"] * m["multiplicative_metrics_prod"]
  m["ego_progress"] = scorer._normalise_progress(
    m["raw_progress"], m["multiplicative_metrics_prod"], masked.max(), cfg
  )
  return int(np.argmax(scorer._pdm_score_no_ec(m, cfg)))
