"""PDM sub-metrics on simulated states, vectorized over proposals, time steps and agents.

Each function takes simulated ego states (P, T, 11) and arrays of a `MetricCache`, and returns
one value per proposal. Sequential rules of NAVSIM (a track that first touches ego in a
not-at-fault way is ignored afterwards) are evaluated as "classify the first contact of each
(proposal, track) pair", which is what the sequential loop computes.

Shapes: P proposals, T = 41 simulated states, A agents, N polygons, K TTC look-ahead offsets.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
from scipy.signal import savgol_filter

from drivefuture_jax.geometry import along_heading, box_corners
from drivefuture_jax.metrics.pdm import geometry
from drivefuture_jax.metrics.pdm.metric_cache import (
  DRIVABLE_KINDS,
  INTERSECTION_KIND,
  NUM_AGENT_CLASSES,
)
from drivefuture_jax.metrics.pdm.simulation import PACIFICA, StateIndex, VehicleParameters

STOPPED_SPEED_COLLISION = 5e-2
AHEAD_ANGLE = np.deg2rad(30.0)
BEHIND_ANGLE = np.deg2rad(150.0)


def ego_coords(states: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
  """Ego box corners and centre from rear-axle states.

  Args:
    states: (..., 11).

  Returns:
    (..., 5, 2): front-left, rear-left, rear-right, front-right, centre.
  """
  centre = along_heading(states[..., :3], vehicle.rear_axle_to_center)
  h = states[..., StateIndex.HEADING]
  corners = box_corners(centre[..., 0], centre[..., 1], h, vehicle.length, vehicle.width)
  return np.concatenate([corners, centre[..., None, :]], axis=-2)


# Drivable-area layers of NAVSIM's `_calculate_ego_area` (ROADBLOCK, INTERSECTION, DRIVABLE_AREA,
# CARPARK_AREA).
DRIVABLE_AREA_KINDS = [
  DRIVABLE_KINDS.index(k) for k in ("roadblock", "intersection", "carpark", "drivable_area")
]


def ego_areas(coords: np.ndarray, states: np.ndarray, cache) -> dict[str, np.ndarray]:
  """Map flags per proposal and step (NAVSIM `_calculate_ego_area`).

  Point-in-polygon results stay packed as bit words over the polygons of a group, so the flags
  are word operations: a lane holds a corner when its bit is set in that corner's word, more
  than one lane touches the box when the union of the corner words has more than one bit, and a
  lane holds all four corners when their intersection is not empty.

  Args:
    coords: (P, T, 5, 2) from `ego_coords`; states: (P, T, 11).
    cache: MetricCache.

  Returns:
    dict of (P, T) bool: multiple_lanes, non_drivable_area, oncoming_traffic, intersection
    (centre in an intersection), rear_axle_in_intersection.
  """
  lane = geometry.points_in_polygons_packed(cache.lanes, coords)  # (P, T, 5, KL)
  pts = np.concatenate([coords, states[..., None, :2]], axis=-2)  # (P, T, 6, 2)
  drv = geometry.points_in_polygons_packed(cache.drivable, pts)  # (P, T, 6, KD)
  c0, c1, c2, c3 = lane[..., 0, :], lane[..., 1, :], lane[..., 2, :], lane[..., 3, :]
  touched = np.bitwise_count(c0 | c1 | c2 | c3).sum(-1)
  holds_all = ((c0 & c1 & c2 & c3) != 0).any(-1)
  multiple = (touched > 1) & ~holds_all
  # A corner is drivable when a ROADBLOCK, INTERSECTION, DRIVABLE_AREA or CARPARK_AREA polygon
  # holds it. Lanes do not count, and NAVSIM's drivable map holds no roadblock-connector
  # polygons (only their lane connectors), so a corner in a connector outside any intersection is
  # off-road.
  is_area = geometry.polygon_mask(np.isin(cache.drivable_kind, DRIVABLE_AREA_KINDS))
  corner_ok = ((drv[..., :4, :] & is_area) != 0).any(-1)
  non_drivable = ~corner_ok.all(-1)
  on_route = geometry.polygon_mask(np.asarray(cache.lane_on_route, dtype=bool))
  oncoming = ~((lane[..., 4, :] & on_route) != 0).any(-1)
  is_inter = geometry.polygon_mask(cache.drivable_kind == INTERSECTION_KIND)
  center_inter = ((drv[..., 4, :] & is_inter) != 0).any(-1)
  rear_inter = ((drv[..., 5, :] & is_inter) != 0).any(-1)
  return dict(
    multiple_lanes=multiple,
    non_drivable_area=non_drivable,
    oncoming_traffic=oncoming,
    intersection=center_inter,
    rear_axle_in_intersection=rear_inter,
  )


def _relative_angle(ego_xy: np.ndarray, ego_heading: np.ndarray, agent_xy: np.ndarray):
  """Angle between the ego heading and the ego->agent vector, as nuPlan computes it.

  nuPlan's `get_agent_relative_angle` normalises the vector first, takes the dot product with
  the heading and calls arccos without clipping. For an agent straight ahead (or behind),
  rounding can push the dot product past 1 and the angle is NaN, which its comparisons treat as
  neither ahead nor behind (an agent right ahead then does not fail TTC). We keep that, in the
  same order of operations (the 2-vector dot product is a plain sum of the two products).

  Returns:
    (...) angle in [0, pi], or NaN where nuPlan's is NaN.
  """
  v = agent_xy - ego_xy
  norm = np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])
  with np.errstate(invalid="ignore", divide="ignore"):
    dot = np.cos(ego_heading) * (v[..., 0] / norm) + np.sin(ego_heading) * (v[..., 1] / norm)
    return np.arccos(dot)


# Margin (m) of the single-precision bounding-circle prefilter, far above its rounding.
_PREFILTER_MARGIN = 1e-2


def _agent_pack(boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """(..., A, 5) boxes -> (7, ..., A) x, y, bounding radius, cos, sin, half length, half width.

  x is NaN where the agent is not valid, which removes it from every test.
  """
  return np.stack(
    [
      np.where(valid, boxes[..., 0], np.nan),
      boxes[..., 1],
      0.5 * np.hypot(boxes[..., 3], boxes[..., 4]),
      np.cos(boxes[..., 2]),
      np.sin(boxes[..., 2]),
      boxes[..., 3] / 2.0,
      boxes[..., 4] / 2.0,
    ]
  )


def _box_contacts(ego, agents, origin, vehicle=PACIFICA):
  """All (proposal, step, agent) whose ego and agent boxes intersect (separating axes).

  Intersecting boxes have overlapping bounding circles, so a dense bounding-circle test over all
  triples, in single precision relative to `origin` and with a margin far above its rounding,
  loses no contact; the exact box test then runs on its candidates only.

  Args:
    ego: (4, P, S) box centre x, y and heading cos, sin; x NaN for steps not to test.
    agents: (7, S, A) from `_agent_pack`.
    origin: (2,) a point near the scene, subtracted before the single-precision test.

  Returns:
    (p, s, a) index arrays of the contacts.
  """
  _, p, n = ego.shape
  a = agents.shape[-1]
  radius = agents[2] + (0.5 * np.hypot(vehicle.length, vehicle.width) + _PREFILTER_MARGIN)
  # (step, agent) pairs whose circle reaches the box around all proposals' centres at the step;
  # the others meet no proposal (a margin far above rounding keeps this conservative).
  with np.errstate(invalid="ignore"), warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)  # steps without a centre to test
    lo_x, hi_x = np.nanmin(ego[0], axis=0)[:, None], np.nanmax(ego[0], axis=0)[:, None]
    lo_y, hi_y = np.nanmin(ego[1], axis=0)[:, None], np.nanmax(ego[1], axis=0)[:, None]
    gx = np.maximum(np.maximum(lo_x - agents[0], agents[0] - hi_x), 0.0)
    gy = np.maximum(np.maximum(lo_y - agents[1], agents[1] - hi_y), 0.0)
    st, sa = np.nonzero(gx * gx + gy * gy <= (radius + _PREFILTER_MARGIN) ** 2)
  # The single-precision test over (pair, P): the proposal axis, the longest, is innermost.
  ex = (ego[0].T - origin[0]).astype(np.float32)
  ey = (ego[1].T - origin[1]).astype(np.float32)
  qx = (agents[0] - origin[0]).astype(np.float32)[st, sa, None]
  qy = (agents[1] - origin[1]).astype(np.float32)[st, sa, None]
  reach = (radius**2).astype(np.float32)[st, sa, None]
  dx = ex[st] - qx
  dy = ey[st] - qy
  np.square(dx, out=dx)
  np.square(dy, out=dy)
  dx += dy
  flat = np.flatnonzero(dx <= reach)
  pair, ip = np.divmod(flat, p)
  it, ia = st[pair], sa[pair]
  fa = it * a + ia
  fe = ip * n + it
  e = ego.reshape(4, -1)
  q = agents.reshape(7, -1)
  hit = geometry.oriented_boxes_intersect(
    q[0].take(fa) - e[0].take(fe),
    q[1].take(fa) - e[1].take(fe),
    e[2].take(fe),
    e[3].take(fe),
    vehicle.length / 2.0,
    vehicle.width / 2.0,
    q[3].take(fa),
    q[4].take(fa),
    q[5].take(fa),
    q[6].take(fa),
  )
  return ip[hit], it[hit], ia[hit]


def _box_contacts_per_row(ego, agents, origin, vehicle=PACIFICA):
  """`_box_contacts` with agents of their own per proposal: agents (7, P, S, A)."""
  _ = ego.shape
  reach = agents[2] + 0.5 * np.hypot(vehicle.length, vehicle.width) + _PREFILTER_MARGIN
  dx = agents[0] - ego[0][..., None]
  dy = agents[1] - ego[1][..., None]
  with np.errstate(invalid="ignore"):
    near = dx * dx + dy * dy <= reach * reach  # (P, S, A)
  ip, it, ia = np.nonzero(near)
  if len(ip) == 0:
    return ip, it, ia
  e = ego[:, ip, it]
  q = agents[:, ip, it, ia]
  hit = geometry.oriented_boxes_intersect(
    q[0] - e[0], q[1] - e[1], e[2], e[3], vehicle.length / 2.0, vehicle.width / 2.0, *q[3:]
  )
  return ip[hit], it[hit], ia[hit]


def _first_contact(hit_p, hit_a, order, num_agents):
  """Indices (into the hit list) of the earliest contact of every (proposal, agent) pair."""
  if len(hit_p) == 0:
    return np.zeros((0,), dtype=np.int64)
  key = hit_p.astype(np.int64) * num_agents + hit_a
  first = np.full(int(key.max()) + 1, np.iinfo(np.int64).max)
  order = order.astype(np.int64)
  np.minimum.at(first, key, order)
  return np.flatnonzero(order == first[key])


def first_seen_speed(velocity: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """Speed of each agent at the first step it is present.

  NAVSIM classifies a collision with the object `PDMObservation.unique_objects` keeps for the
  track, the first one seen over the horizon, so a car that was moving when first seen counts
  as moving even if it has stopped at the contact (and the other way round).

  Args:
    velocity: (..., T, A, 2); valid: (..., T, A).

  Returns:
    (..., A) speeds (0 where the agent is never present).
  """
  first = np.argmax(valid, axis=-2)[..., None, :, None]  # (..., 1, A, 1)
  v0 = np.take_along_axis(velocity, first, axis=-3)[..., 0, :, :]
  return np.where(valid.any(-2), np.hypot(v0[..., 0], v0[..., 1]), 0.0)


def no_at_fault_collision(states, coords, areas, cache, vehicle=PACIFICA, traffic=None):
  """NC per proposal: 0 (agent at fault), 0.5 (static object at fault) or 1.

  Args:
    states: (P, T, 11); coords: (P, T, 5, 2); areas: from `ego_areas`.
    traffic: optional per-proposal (boxes (P, T, A, 5), velocity (P, T, A, 2), valid (P, T, A))
      replacing the cache's logged agents (reactive traffic).

  Returns:
    (nc (P,), collision_step (P,) with inf for none).
  """
  p, t = states.shape[:2]
  nc = np.ones(p)
  first_t = np.full(p, np.inf)
  h = states[..., StateIndex.HEADING]
  ego = np.stack([coords[:, :, 4, 0], coords[:, :, 4, 1], np.cos(h), np.sin(h)])
  if traffic is None:
    boxes, velocity, valid = cache.agent_boxes[:t], cache.agent_velocity[:t], cache.agent_valid[:t]
    contacts, a = _box_contacts, boxes.shape[1]
  else:
    boxes, velocity, valid = (x[:, :t] for x in traffic)
    contacts, a = _box_contacts_per_row, boxes.shape[2]
  if a == 0:
    return nc, first_t
  ip, it, ia = contacts(ego, _agent_pack(boxes, valid), cache.ego_state[:2], vehicle)
  if len(ip) == 0:
    return nc, first_t
  sel = _first_contact(ip, ia, it, a)
  ip, it, ia = ip[sel], it[sel], ia[sel]
  speed0 = first_seen_speed(velocity, valid)
  if traffic is None:
    box, track_speed = boxes[it, ia], speed0[ia]
  else:
    box, track_speed = boxes[ip, it, ia], speed0[ip, ia]
  ego_box = coords[ip, it, :4]
  agent_corners = box_corners(*np.moveaxis(box, -1, 0))
  st = states[ip, it]
  ego_speed = np.hypot(st[:, StateIndex.VELOCITY_X], st[:, StateIndex.VELOCITY_Y])
  is_agent = cache.agent_class[ia] < NUM_AGENT_CLASSES
  track_stopped = ~is_agent | (track_speed <= STOPPED_SPEED_COLLISION)
  angle = _relative_angle(st[:, :2], st[:, StateIndex.HEADING], geometry.box_centroids(box))
  behind = angle > BEHIND_ANGLE
  front = geometry.segment_intersects_box(ego_box[:, 0], ego_box[:, 3], agent_corners)
  ego_stopped = ego_speed <= STOPPED_SPEED_COLLISION
  stopped_track = ~ego_stopped & track_stopped
  active = ~ego_stopped & ~track_stopped & ~behind
  risky = areas["multiple_lanes"][ip, it] | areas["non_drivable_area"][ip, it]
  at_fault = (active & front) | stopped_track | (active & ~front & risky)
  penalty = np.where(is_agent, 0.0, 0.5)
  np.minimum.at(nc, ip[at_fault], penalty[at_fault])
  np.minimum.at(first_t, ip[at_fault], it[at_fault].astype(float))
  return nc, first_t


def time_to_collision(
  states,
  coords,
  areas,
  cache,
  *,
  num_eval_steps,
  horizon_s=1.0,
  stopped_speed=5e-3,
  vehicle=PACIFICA,
  traffic=None,
):
  """TTC per proposal (0 or 1): constant-velocity projections 0, 0.3, 0.6, 0.9 s ahead.

  Args:
    states: (P, T, 11); coords: (P, T, 5, 2); areas: from `ego_areas`.
    num_eval_steps: steps t = 0 .. num_eval_steps - 1 are checked (32 in v2, 41 in v1).
    traffic: optional per-proposal agents as in `no_at_fault_collision`.

  Returns:
    (P,) TTC scores.
  """
  p = states.shape[0]
  offsets = np.arange(0, int(horizon_s * 10), 3)  # (K,)
  obs_t = cache.agent_boxes.shape[0]
  ttc = np.ones(p)
  a = cache.agent_boxes.shape[1]
  if a == 0:
    return ttc
  steps = np.arange(num_eval_steps)
  target = steps[:, None] + offsets[None]  # (S, K)
  usable = target < obs_t
  target_c = np.minimum(target, obs_t - 1)
  speed = np.hypot(states[:, :num_eval_steps, 3], states[:, :num_eval_steps, 4])  # (P, S)
  heading = states[:, :num_eval_steps, 2]
  dxy = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]  # (P, S, 2)
  shift = dxy[:, :, None, :] * (offsets * 0.1)[None, None, :, None]  # (P, S, K, 2)
  proj_center = coords[:, :num_eval_steps, None, 4] + shift  # (P, S, K, 2)
  s_, k_ = proj_center.shape[1:3]
  if traffic is not None:
    boxes = traffic[0][:, target_c]  # (P, S, K, A, 5)
    valid = traffic[2][:, target_c] & usable[..., None]
  else:
    boxes = cache.agent_boxes[target_c]  # (S, K, A, 5)
    valid = cache.agent_valid[target_c] & usable[..., None]
  moving = speed >= stopped_speed  # (P, S)
  ego = np.empty((4, p, s_, k_))
  ego[0] = np.where(moving[..., None], proj_center[..., 0], np.nan)
  ego[1] = proj_center[..., 1]
  ego[2] = np.cos(heading)[..., None]
  ego[3] = np.sin(heading)[..., None]
  if traffic is not None:
    flat_boxes = boxes.reshape(p, s_ * k_, a, 5)
    agents = _agent_pack(flat_boxes, valid.reshape(p, s_ * k_, a))
    ip, isk, ia = _box_contacts_per_row(
      ego.reshape(4, p, s_ * k_), agents, cache.ego_state[:2], vehicle
    )
  else:
    flat_boxes = boxes.reshape(s_ * k_, a, 5)
    agents = _agent_pack(flat_boxes, valid.reshape(s_ * k_, a))
    ip, isk, ia = _box_contacts(ego.reshape(4, p, s_ * k_), agents, cache.ego_state[:2], vehicle)
  if len(ip) == 0:
    return ttc
  sel = _first_contact(ip, ia, isk, a)
  ip, isk, ia = ip[sel], isk[sel], ia[sel]
  i_s = isk // k_
  st = states[ip, i_s]
  box = flat_boxes[ip, isk, ia] if traffic is not None else flat_boxes[isk, ia]
  centroid = geometry.box_centroids(box)
  angle = _relative_angle(st[:, :2], st[:, 2], centroid)
  risky = (
    areas["multiple_lanes"][ip, i_s]
    | areas["non_drivable_area"][ip, i_s]
    | areas["rear_axle_in_intersection"][ip, i_s]
  )
  fail = (angle < AHEAD_ANGLE) | (risky & ~(angle > BEHIND_ANGLE))
  ttc[ip[fail]] = 0.0
  return ttc


def traffic_light_compliance(coords, cache):
  """TLC per proposal: 0 if the ego box touches a red on-route connector at any step.

  Args:
    coords: (P, T, 5, 2).

  Returns:
    (P,) scores.
  """
  p, t = coords.shape[:2]
  r = cache.red_light_edges.shape[0]
  tlc = np.ones(p)
  if r == 0:
    return tlc
  active = cache.red_light_active[:t]  # (T, R)
  it, ir = np.nonzero(active)
  if len(it) == 0:
    return tlc
  edges = cache.red_light_edges[ir]  # (M, E, 4)
  boxes = coords[:, it, :4]  # (P, M, 4, 2)
  # Bounding-box prefilter.
  with np.errstate(invalid="ignore"):
    ex = np.concatenate([edges[..., 0], edges[..., 2]], -1)
    ey = np.concatenate([edges[..., 1], edges[..., 3]], -1)
    lo = np.stack([np.nanmin(ex, -1), np.nanmin(ey, -1)], -1)
    hi = np.stack([np.nanmax(ex, -1), np.nanmax(ey, -1)], -1)
  blo, bhi = boxes.min(-2), boxes.max(-2)
  near = np.all((blo <= hi[None]) & (lo[None] <= bhi), axis=-1)  # (P, M)
  pp, mm = np.nonzero(near)
  if len(pp) == 0:
    return tlc
  box = boxes[pp, mm]  # (Q, 4, 2)
  e = edges[mm]  # (Q, E, 4)
  # (a) an ego corner inside the polygon.
  q = len(pp)
  corner_in = (
    geometry.crossing_parity(box.reshape(q * 4, 2), np.repeat(e, 4, axis=0)).reshape(q, 4).any(-1)
  )
  # (b) a polygon vertex inside the box, (c) edges crossing.
  verts = e[..., :2]
  finite = np.isfinite(verts[..., 0])
  vin = geometry.points_in_boxes(np.nan_to_num(verts), box[:, None]) & finite
  b0 = box[:, [0, 1, 2, 3]]
  b1 = box[:, [1, 2, 3, 0]]
  cross = (
    geometry.segments_intersect(
      b0[:, :, None], b1[:, :, None], e[:, None, :, :2], e[:, None, :, 2:]
    )
    & finite[:, None]
  )
  touch = corner_in | vin.any(-1) | cross.any((-1, -2))
  tlc[pp[touch]] = 0.0
  return tlc


def drivable_area_compliance(areas):
  """DAC per proposal: 0 if any corner leaves the drivable area at any step."""
  return np.where(areas["non_drivable_area"].any(-1), 0.0, 1.0)


def driving_direction_compliance(
  coords,
  areas,
  *,
  intersection_exception: bool,
  horizon_steps: int = 10,
  compliance_threshold=2.0,
  violation_threshold=6.0,
):
  """DDC per proposal: 1, 0.5 or 0 from the oncoming-lane progress within any 1 s window.

  Args:
    coords: (P, T, 5, 2); areas: from `ego_areas`.
    intersection_exception: v2 ignores steps with the centre inside an intersection.
  """
  center = coords[:, :, 4]
  prog = np.zeros(center.shape[:2])
  prog[:, 1:] = np.linalg.norm(center[:, 1:] - center[:, :-1], axis=-1)
  mask = areas["oncoming_traffic"]
  if intersection_exception:
    mask = mask & ~areas["intersection"]
  prog = np.where(mask, prog, 0.0)
  cs = np.concatenate([np.zeros((prog.shape[0], 1)), np.cumsum(prog, axis=1)], axis=1)
  t = np.arange(prog.shape[1])
  lo = np.maximum(0, t - horizon_steps)
  window = cs[:, t + 1] - cs[:, lo]
  worst = window.max(-1)
  return np.where(
    worst < compliance_threshold, 1.0, np.where(worst < violation_threshold, 0.5, 0.0)
  )


def centerline_projection(coords, cache):
  """Arc length along the centerline and distance to it of the box centres: (P, T) each."""
  return geometry.polyline_project(cache.centerline, coords[:, :, 4])


def raw_progress(coords, cache, along=None):
  """Progress (m) of the box centre along the centerline, clipped at 0: (P,).

  Args:
    coords: (P, T, 5, 2).
    along: optional (P, T) arc lengths from `centerline_projection`.
  """
  if along is None:
    along, _ = geometry.polyline_project(cache.centerline, coords[:, [0, -1], 4])
  return np.maximum(along[:, -1] - along[:, 0], 0.0)


def lane_keeping(coords, areas, cache, *, deviation_limit=0.5, window_steps=20, dist=None):
  """LK per proposal: 0 after `window_steps` consecutive non-intersection steps off-centre.

  Args:
    dist: optional (P, T) centre distances from `centerline_projection`.
  """
  if dist is None:
    _, dist = centerline_projection(coords, cache)
  skip = areas["intersection"]
  exceed = (dist > deviation_limit) & ~skip
  reset = ~skip & ~exceed
  p, t = exceed.shape
  idx = np.broadcast_to(np.arange(t), (p, t))
  last_reset = np.maximum.accumulate(np.where(reset, idx, -1), axis=1)
  cs = np.cumsum(exceed, axis=1)
  at_reset = np.where(last_reset >= 0, np.take_along_axis(cs, np.maximum(last_reset, 0), axis=1), 0)
  run = cs - at_reset
  return np.where((run >= window_steps).any(-1), 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Comfort

COMFORT_BOUNDS = dict(
  lon_accel=(-4.05, 2.40),
  lat_accel=(-4.89, 4.89),
  jerk=(-8.37, 8.37),
  lon_jerk=(-4.13, 4.13),
  yaw_accel=(-1.93, 1.93),
  yaw_rate=(-0.95, 0.95),
)
EC_THRESHOLDS = dict(acceleration=0.7, jerk=0.5, yaw_rate=0.1, yaw_accel=0.1)


@functools.lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
  """(n, n) matrix M with savgol_filter(y) == y @ M along the last axis (the filter is linear)."""
  return savgol_filter(
    np.eye(n), window_length=min(window, n), polyorder=poly, deriv=deriv, delta=delta, axis=-1
  )


def _savgol(y: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0):
  return y @ _savgol_operator(y.shape[-1], window, poly, deriv, float(delta))


def _phase_unwrap(h: np.ndarray) -> np.ndarray:
  adj = np.zeros_like(h)
  adj[..., 1:] = np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
  return h - 2 * np.pi * adj


def _acceleration(states, coordinate, window=8, center=False, vehicle=PACIFICA):
  ax = states[..., StateIndex.ACCELERATION_X]
  ay = states[..., StateIndex.ACCELERATION_Y]
  if center and coordinate in ("x", "y"):
    # nuPlan's rigid-body shift of the rear-axle acceleration to the box centre.
    w = states[..., StateIndex.ANGULAR_VELOCITY]
    alpha = states[..., StateIndex.ANGULAR_ACCELERATION]
    ax = ax + vehicle.rear_axle_to_center * (w**2 + alpha)
  if coordinate == "x":
    a = ax
  elif coordinate == "y":
    a = ay
  else:
    a = np.hypot(ax, ay)
  n = a.shape[-1]
  return np.round(_savgol(a, min(window, n), 2), 8)


def _jerk(states, coordinate, dt, window=15, center=False):
  # v2 differentiates the same (centre-shifted for "x") acceleration its acceleration check uses.
  a = _acceleration(states, coordinate, center=center)
  return np.round(_savgol(a, window, 2, 1, dt), 8)


def _yaw_rate(states, dt, deriv=1, poly=2):
  return np.round(_savgol(_phase_unwrap(states[..., StateIndex.HEADING]), 5, poly, deriv, dt), 8)


def _within(x, lo, hi):
  return np.all((x > lo) & (x < hi), axis=-1)


def is_comfortable(
  states: np.ndarray,
  *,
  center_acceleration: bool,
  dt: float = 0.1,
  full_windows: bool | None = None,
):
  """The six nuPlan comfort checks, all steps strictly within bounds.

  Args:
    states: (P, T, 11) states at uniform `dt` spacing.
    center_acceleration: lon/lat acceleration at the box centre (v2) or rear axle (v1).
    full_windows: filter the lon/lat accelerations and both jerks with a window as long as the
      sequence, as NAVSIM v1.1's checks do (`window_length=n_time`); False uses v2's defaults
      (8 for accelerations, 15 for jerks), which follow short braking that a full-length
      window smooths away. None: the version implied by `center_acceleration`.

  Returns:
    (P,) bool.
  """
  n = states.shape[-2]
  if full_windows is None:
    full_windows = not center_acceleration
  acc_window, jerk_window = (n, n) if full_windows else (8, 15)
  b = COMFORT_BOUNDS
  center = center_acceleration
  ok = _within(_acceleration(states, "x", window=acc_window, center=center), *b["lon_accel"])
  ok &= _within(_acceleration(states, "y", window=acc_window, center=center), *b["lat_accel"])
  ok &= _within(_jerk(states, "magnitude", dt, window=jerk_window), *b["jerk"])
  ok &= _within(_jerk(states, "x", dt, window=jerk_window, center=center), *b["lon_jerk"])
  ok &= _within(_yaw_rate(states, dt, deriv=2, poly=3), *b["yaw_accel"])
  ok &= _within(_yaw_rate(states, dt), *b["yaw_rate"])
  return ok


def two_frame_extended_comfort(
  current: np.ndarray, previous: np.ndarray, *, frame_offset_s: float = 0.5, dt: float = 0.1
) -> np.ndarray:
  """EC: RMS differences of comfort signals over the overlap of consecutive frames.

  Args:
    current: (P, T, 11) simulated states of this frame.
    previous: (P, T, 11) simulated states of the frame `frame_offset_s` earlier.

  Returns:
    (P,) float, 1.0 or 0.0.
  """
  if not 0.0 < frame_offset_s < 0.55:
    raise ValueError(f"frames must be 0 < dt < 0.55 s apart, got {frame_offset_s}")
  overlap = int(round(frame_offset_s / dt))
  cur = current[:, :-overlap] if overlap else current
  prev = previous[:, overlap:]

  def feats(s):
    return dict(
      acceleration=_acceleration(s, "magnitude"),
      jerk=_jerk(s, "magnitude", dt),
      yaw_rate=_yaw_rate(s, dt),
      yaw_accel=_yaw_rate(s, dt, deriv=2, poly=2),
    )

  fc, fp = feats(cur), feats(prev)
  ok = np.ones(current.shape[0], dtype=bool)
  for name, thr in EC_THRESHOLDS.items():
    rms = np.sqrt(np.mean((fc[name] - fp[name]) ** 2, axis=-1))
    ok &= rms <= thr
  return ok.astype(np.float64)
