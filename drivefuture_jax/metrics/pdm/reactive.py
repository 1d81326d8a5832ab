"""Reactive IDM traffic of NAVSIM's two-stage scoring (`NavsimIDMTrafficAgents`).

What follows nuPlan / NAVSIM exactly (file that decides each rule in brackets):

- Start (`navsim_idm_agents_builder.build_idm_agents_on_map_rails`, nuPlan
  `idm_agents_builder.get_starting_segment`): each vehicle present at t = 0, in the cache's agent
  order, takes the lanes holding its centre (or, inside an intersection only, the lane connectors
  holding it) and among them the one whose nearest baseline pose has the smallest unwrapped heading
  difference. The nearest pose is the baseline point nearest to the centre with the heading towards
  the point 0.5 m further on (backwards at the very end; `NuPlanPolylineMapObject`). Vehicles more
  than `idm_snap_threshold` from it, or whose snapped box touches the true ego footprint or an
  earlier snapped vehicle, are not simulated. The speed is |v| of the log, the target speed the
  lane's speed limit or 10 m/s, the progress the arc length of the centre's projection.
- Path (`idm.utils.create_path_from_se2`): the baseline vertices without repeated points and
  without the last vertex (that function zips against the n - 1 progress differences). Poses at a
  progress interpolate x, y and heading linearly (`InterpolatedPath`), at the progress clamped to
  the path.
- Step k = 1 ... T - 1 (`NavsimIDMAgentManager.propagate_agents`): the ego occupancy is the box of
  simulated state k - 1 centred on its rear axle (`build_ego_state_from_simulated_ego_states`);
  vehicles whose clamped pose is more than `radius` from that point leave for good. Then the
  vehicles move ONE BY ONE in order, each seeing the footprints and speeds already updated by
  earlier vehicles in this step: the candidates are the occupancy geometries meeting its path to
  go (from its clamped progress to the end, or the last segment when at the end;
  `trim_path_up_to_progress`) buffered by width / 2 with flat caps; the leader is the one nearest
  in Euclidean polygon distance to the vehicle's own occupancy geometry
  (`STRTreeOccupancyMap.get_nearest_entry_to`), its speed projected on the heading difference
  (ego: |rear-axle velocity| and rear-axle heading), with `length_rear` 0. Without one the lead
  distance is the progress left to the path end (unclamped) and `length_rear` half the length.
  Forward Euler IDM (`IDMPolicy.solve_forward_euler_idm_policy`, exponent 4, acceleration clipped,
  speed floored at 0). The vehicle's occupancy becomes its projected footprint: its box united with
  its path from progress - length / 2 to progress + length / 2 + speed x headway (both clamped;
  `trim_path`, the last segment when both clamp to the end) buffered by width / 2 with flat caps
  (`IDMAgent.projected_footprint`). Before their first update vehicles occupy their snapped boxes.
- Output (`NavsimIDMAgents.get_observation`): the boxes of the remaining vehicles, velocity
  speed x path heading, plus the t = 0 boxes of vehicles that are parked (|v| < 0.1 and outside
  lanes and intersections) or farther than the snap threshold from their lane, unless they touch
  a simulated box of that step. Other vehicles vanish after t = 0; non-vehicles replay the log.
  Without traffic lights in NAVSIM's metric cache no route extension and no stop lines occur.

Geometry is exact arrays of oriented rectangles: a box, or a path segment clipped to a progress
range and widened by width / 2. Intersections are separating-axis tests (touching counts) and
distances the exact rectangle-rectangle distances. Remaining approximations: the round joins GEOS
adds on the outer side of path bends are left out of buffers (exact for straight paths; at a bend
of angle a the missing wedge has radius width / 2 and angle a), buffers use the path simplified
to within `GEOMETRY_TOLERANCE` (GEOS itself simplifies buffer input lines by 1 % of the buffer
distance), NAVSIM's 1e-5 polygon simplification is left out, and equally distant leaders are
resolved towards the lowest agent index, then the ego (the occupancy map's insertion order).

The map work happens once in `idm_arrays` at cache build time; `simulate` is array code over R
ego rollouts, with loops over the steps and the vehicles (in order, as NAVSIM). Each vehicle tests
only the ego and the vehicles whose paths ever come within reach of its corridor (a static list),
and computes polygon distances only for the geometries that meet its corridor.

Shapes: R ego rollouts, T = 41 steps, A agents, N simulated vehicles, M path vertices, S segments,
P = 1 + S occupancy pieces (box, then path segments).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drivefuture_jax.metrics.pdm import geometry
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

MODE_REPLAY = 0  # not a vehicle: log replay
MODE_IDM = 1  # vehicle on a baseline path
MODE_OFF_PATH = 2  # vehicle without a path (replayed standing or dropped)
GEOMETRY_TOLERANCE = 0.01  # m, path simplification of the buffered corridors and footprints
HEADING_LOOKAHEAD = 0.5  # m, `NuPlanPolylineMapObject` distance_for_heading_estimation
_EPS = 1e-9


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReactiveConfig:
  """`navsim_IDM_traffic_agents.yaml` (`NavsimIDMAgents`) constants."""

  target_velocity: float = 10.0
  min_gap_to_lead_agent: float = 1.0
  headway_time: float = 1.5
  accel_max: float = 1.0
  decel_max: float = 2.0
  radius: float = 100.0
  idm_snap_threshold: float = 3.0
  parked_speed: float = 0.1
  exponent: float = 4.0
  dt: float = 0.1


def _arc(xy: np.ndarray) -> np.ndarray:
  return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=-1))])


def _interp_xy(xy: np.ndarray, cum: np.ndarray, s: float) -> np.ndarray:
  s = min(max(s, 0.0), cum[-1])
  return np.array([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])])


def nearest_pose(line: np.ndarray, point: np.ndarray) -> tuple[float, np.ndarray, float, float]:
  """Projection of a point on a polyline as nuPlan's baseline `get_nearest_pose_from_position`.

  Args:
    line: (M, 2) vertices; point: (2,).

  Returns:
    arc length, nearest point (2,), heading towards the point 0.5 m further on, distance.
  """
  a, b = line[:-1], line[1:]
  ab = b - a
  l2 = (ab**2).sum(-1)
  t = np.clip(((point - a) * ab).sum(-1) / np.maximum(l2, 1e-300), 0.0, 1.0)
  t = np.where(l2 > 0, t, 0.0)
  q = a + t[:, None] * ab
  d = np.linalg.norm(q - point, axis=-1)
  i = int(np.argmin(d))
  cum = _arc(line)
  s = float(cum[i] + t[i] * np.sqrt(l2[i]))
  p1 = _interp_xy(line, cum, s)
  p2 = _interp_xy(line, cum, s + HEADING_LOOKAHEAD)
  if np.array_equal(p1, p2):
    p0 = _interp_xy(line, cum, s - HEADING_LOOKAHEAD)
    h = np.arctan2(p1[1] - p0[1], p1[0] - p0[0])
  else:
    h = np.arctan2(p2[1] - p1[1], p2[0] - p1[0])
  return s, p1, float(h), float(d[i])


def idm_path(baseline: np.ndarray) -> np.ndarray:
  """nuPlan's IDM path of a baseline (M, 3): repeated points and the last vertex dropped.

  Baselines of two vertices (which NAVSIM cannot turn into a path) are kept whole.
  """
  base = np.asarray(baseline, dtype=np.float64)
  if len(base) < 3:
    return base
  diff = np.diff(_arc(base[:, :2]))
  keep = ~np.isclose(diff, 0.0)
  out = base[:-1][keep]
  return out if len(out) >= 2 else base


def idm_arrays(
  boxes0: np.ndarray,
  velocity0: np.ndarray,
  present0: np.ndarray,
  is_vehicle: np.ndarray,
  ego_state: np.ndarray,
  lanes: list,
  intersections: list,
  lane_paths: dict,
  speed_limits: dict,
  config: ReactiveConfig = ReactiveConfig(),
) -> dict[str, np.ndarray]:
  """Initial IDM states of the vehicles at t = 0 (`build_idm_agents_on_map_rails`).

  Args:
    boxes0: (A, 5) boxes at t = 0; velocity0: (A, 2); present0: (A,) present at t = 0.
    is_vehicle: (A,) vehicle class.
    ego_state: (11,) initial ego state (its true footprint blocks overlapping vehicles).
    lanes: `builder.MapPolygon`s of kind "lane" / "lane_connector".
    intersections: shapely polygons of the intersections.
    lane_paths: lane id -> (M, 3) baseline path; speed_limits: lane id -> m/s or None.

  Returns:
    dict of idm_mode (A,) int8, idm_path (A, M, 3) (padded with the last vertex),
    idm_path_length (A,), idm_progress (A,), idm_speed (A,), idm_target_velocity (A,),
    idm_box (A, 5) snapped boxes, idm_parked (A,) bool (replayed standing when not simulated).
  """
  import shapely

  from drivefuture_jax.metrics.pdm.submetrics import ego_coords

  a = boxes0.shape[0]
  mode = np.where(is_vehicle, MODE_OFF_PATH, MODE_REPLAY).astype(np.int8)
  path_list = [None] * a
  length = np.zeros(a)
  progress = np.zeros(a)
  speed = np.zeros(a)
  target = np.full(a, config.target_velocity)
  snapped = np.array(boxes0, dtype=np.float64, copy=True)
  parked = np.zeros(a, dtype=bool)
  todo = np.flatnonzero(present0 & is_vehicle)
  if len(todo) == 0:
    return _pack(mode, path_list, length, progress, speed, target, snapped, parked)
  lane_rows = [p for p in lanes if p.id in lane_paths]
  xs, ys = boxes0[todo, 0], boxes0[todo, 1]
  # One vectorised point-in-polygon matrix per layer instead of per-vehicle predicate loops.
  if lane_rows:
    polys = np.asarray([p.polygon for p in lane_rows], dtype=object)
    holds = shapely.intersects_xy(polys[:, None], xs[None], ys[None])  # (L, V)
  else:
    holds = np.zeros((0, len(todo)), dtype=bool)
  is_lane = np.array([p.kind == "lane" for p in lane_rows], dtype=bool)
  if intersections:
    inter = np.asarray(intersections, dtype=object)
    in_inter = shapely.intersects_xy(inter[:, None], xs[None], ys[None]).any(0)
  else:
    in_inter = np.zeros(len(todo), dtype=bool)
  ego_box = ego_coords(ego_state[None])[0, :4]
  occupied = np.empty((len(todo) + 1, 4, 2))
  occupied[0] = ego_box
  n_occ = 1
  ego_speed = float(np.hypot(ego_state[3], ego_state[4]))
  for col, i in enumerate(todo):
    raw = float(np.hypot(*velocity0[i]))
    stationary = bool(raw < config.parked_speed)  # NaN velocities are not stationary
    v = raw if np.all(np.isfinite(velocity0[i])) else ego_speed
    in_lane = holds[:, col] & is_lane
    if in_lane.any():
      cand = np.flatnonzero(in_lane)
    elif in_inter[col]:
      cand = np.flatnonzero(holds[:, col] & ~is_lane)
    else:
      cand = np.zeros(0, dtype=int)
    in_lane_layer = bool(in_lane.any() or in_inter[col])
    if len(cand) == 0:
      parked[i] = stationary and not in_lane_layer
      continue
    proj = [nearest_pose(lane_paths[lane_rows[c].id][:, :2], boxes0[i, :2]) for c in cand]
    k = int(np.argmin([abs(p[2] - boxes0[i, 2]) for p in proj]))
    s, q, h, dev = proj[k]
    if dev > config.idm_snap_threshold:
      parked[i] = True
      continue
    box = np.array([q[0], q[1], h, boxes0[i, 3], boxes0[i, 4]])
    corners = geometry.box_corners(*box)
    if geometry.boxes_intersect(corners[None], occupied[:n_occ]).any():
      continue
    occupied[n_occ] = corners
    n_occ += 1
    lid = lane_rows[cand[k]].id
    path = idm_path(lane_paths[lid])
    path_list[i] = path
    mode[i] = MODE_IDM
    length[i] = float(_arc(path[:, :2])[-1])
    progress[i] = s
    snapped[i] = box
    speed[i] = v
    limit = speed_limits.get(lid)
    target[i] = limit if limit else config.target_velocity
  return _pack(mode, path_list, length, progress, speed, target, snapped, parked)


def _pack(mode, path_list, length, progress, speed, target, snapped, parked):
  a = len(mode)
  m = max([len(p) for p in path_list if p is not None], default=2)
  paths = np.zeros((a, m, 3))
  for i, p in enumerate(path_list):
    if p is not None:
      paths[i, : len(p)] = p
      paths[i, len(p) :] = p[-1]
  return dict(
    idm_mode=mode,
    idm_path=paths,
    idm_path_length=length,
    idm_progress=progress,
    idm_speed=speed,
    idm_target_velocity=target,
    idm_box=snapped,
    idm_parked=parked,
  )


def _pose_at(paths, cum, s):
  """Poses (R, A, 3) at arc lengths s (R, A) along paths (A, M, 3) with cum (A, M)."""
  m = paths.shape[1]
  idx = np.clip((cum[None] <= s[..., None]).sum(-1) - 1, 0, m - 2)  # (R, A)
  ai = np.broadcast_to(np.arange(paths.shape[0]), idx.shape)
  c0 = cum[ai, idx]
  seg = np.maximum(cum[ai, idx + 1] - c0, 1e-12)
  w = np.clip((s - c0) / seg, 0.0, 1.0)
  p0, p1 = paths[ai, idx], paths[ai, idx + 1]
  xy = p0[..., :2] + w[..., None] * (p1[..., :2] - p0[..., :2])
  # InterpolatedPath interpolates the unwrapped heading, i.e. the short way between vertices.
  dh = (p1[..., 2] - p0[..., 2] + np.pi) % (2 * np.pi) - np.pi
  return np.concatenate([xy, (p0[..., 2] + w * dh)[..., None]], -1)


def _simplify(xy: np.ndarray, tol: float) -> np.ndarray:
  """Indices of the Douglas-Peucker simplification of a polyline (M, 2) to within tol."""
  keep = np.zeros(len(xy), dtype=bool)
  keep[[0, -1]] = True
  stack = [(0, len(xy) - 1)]
  while stack:
    i, j = stack.pop()
    if j <= i + 1:
      continue
    a, b = xy[i], xy[j]
    ab = b - a
    pts = xy[i + 1 : j]
    l2 = float(ab @ ab)
    t = np.clip(((pts - a) @ ab) / l2, 0.0, 1.0) if l2 > 0 else np.zeros(len(pts))
    d = np.linalg.norm(pts - (a + t[:, None] * ab), axis=-1)
    k = int(np.argmax(d))
    if d[k] > tol:
      keep[i + 1 + k] = True
      stack += [(i, i + 1 + k), (i + 1 + k, j)]
  return np.flatnonzero(keep)


@dataclasses.dataclass(frozen=True)
class _Segments:
  """Buffer segments of the vehicles' paths (N, S): endpoints, direction, progress range."""

  a: np.ndarray  # (N, S, 2)
  ab: np.ndarray  # (N, S, 2)
  u: np.ndarray  # (N, S, 2) unit direction
  lo: np.ndarray  # (N, S) progress of the segment start on the IDM path (inf when padding)
  hi: np.ndarray  # (N, S)
  count: np.ndarray  # (N,)
  first_hi: np.ndarray  # (N,) progress of the path's second vertex
  last_lo: np.ndarray  # (N,) progress of the path's second-last vertex


def _segments(paths: np.ndarray, cum: np.ndarray) -> _Segments:
  n, m = paths.shape[:2]
  rows = []
  first_hi, last_lo = np.zeros(n), np.zeros(n)
  for j in range(n):
    nv = int(np.searchsorted(cum[j], cum[j, -1], side="left")) + 1  # drop the padding
    xy = paths[j, :nv, :2]
    first_hi[j], last_lo[j] = cum[j, 1], cum[j, nv - 2]
    rows.append((xy, cum[j, :nv], _simplify(xy, GEOMETRY_TOLERANCE)))
  s = max(len(k) - 1 for _, _, k in rows)
  a = np.zeros((n, s, 2))
  ab = np.zeros((n, s, 2))
  lo = np.full((n, s), np.inf)
  hi = np.full((n, s), np.inf)
  count = np.zeros(n, dtype=int)
  for j, (xy, c, k) in enumerate(rows):
    count[j] = len(k) - 1
    a[j, : count[j]] = xy[k[:-1]]
    ab[j, : count[j]] = xy[k[1:]] - xy[k[:-1]]
    lo[j, : count[j]] = c[k[:-1]]
    hi[j, : count[j]] = c[k[1:]]
  norm = np.linalg.norm(ab, axis=-1, keepdims=True)
  u = np.where(norm > 0, ab / np.maximum(norm, 1e-300), [1.0, 0.0])
  return _Segments(a, ab, u, lo, hi, count, first_hi, last_lo)


def _clip_rects(seg: _Segments, rows, lo, hi, half_width):
  """Path segments of vehicles `rows` clipped to progress [lo, hi] (R, J), widened.

  Returns:
    rects (R, J, S, 6) as (cx, cy, ux, uy, half length, half width), on (R, J, S).
  """
  s_lo, s_hi = seg.lo[rows], seg.hi[rows]  # (J, S)
  a_lo = np.maximum(lo[..., None], s_lo)
  a_hi = np.minimum(hi[..., None], s_hi)
  on = a_hi > a_lo
  finite = np.isfinite(s_lo)
  base = np.where(finite, s_lo, 0.0)
  span = np.maximum(np.where(finite, np.where(finite, s_hi, 1.0) - base, 1.0), 1e-300)
  f0 = np.where(on, (np.where(on, a_lo, 0.0) - base) / span, 0.0)
  f1 = np.where(on, (np.where(on, a_hi, 0.0) - base) / span, 0.0)
  ab = seg.ab[rows]
  centre = seg.a[rows] + 0.5 * (f0 + f1)[..., None] * ab
  half = 0.5 * (f1 - f0) * np.linalg.norm(ab, axis=-1)
  u = np.broadcast_to(seg.u[rows], centre.shape)
  hw = np.broadcast_to(half_width[..., None], half.shape)
  return np.concatenate([centre, u, half[..., None], hw[..., None]], -1), on


def _box_rect(box):
  """(..., 5) boxes -> (..., 6) rectangles."""
  return np.concatenate(
    [
      box[..., :2],
      np.cos(box[..., 2:3]),
      np.sin(box[..., 2:3]),
      box[..., 3:4] / 2,
      box[..., 4:5] / 2,
    ],
    -1,
  )


def _frame(p, q):
  """q's centre and axes in p's frame: along, across, cos and sin of the heading difference."""
  dx, dy = q[..., 0] - p[..., 0], q[..., 1] - p[..., 1]
  pux, puy, qux, quy = p[..., 2], p[..., 3], q[..., 2], q[..., 3]
  return dx * pux + dy * puy, dy * pux - dx * puy, pux * qux + puy * quy, pux * quy - puy * qux


def _rects_intersect(p, q):
  """Separating-axis test of rectangles (..., 6); touching rectangles intersect."""
  lon, lat, c, s = _frame(p, q)
  ac, as_ = np.abs(c), np.abs(s)
  phl, phw, qhl, qhw = p[..., 4], p[..., 5], q[..., 4], q[..., 5]
  # p's axes, then q's (the centre offset rotated by the heading difference).
  ok = np.abs(lon) <= phl + qhl * ac + qhw * as_ + _EPS
  ok &= np.abs(lat) <= phw + qhl * as_ + qhw * ac + _EPS
  ok &= np.abs(lon * c + lat * s) <= qhl + phl * ac + phw * as_ + _EPS
  ok &= np.abs(lat * c - lon * s) <= qhw + phl * as_ + phw * ac + _EPS
  return ok


def _corner_distance(lon, lat, c, s, phl, phw, qhl, qhw):
  """Smallest distance of q's corners to rectangle p, in p's frame."""
  best = None
  for sl, sw in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
    x = lon + sl * qhl * c - sw * qhw * s
    y = lat + sl * qhl * s + sw * qhw * c
    d = np.hypot(np.maximum(np.abs(x) - phl, 0.0), np.maximum(np.abs(y) - phw, 0.0))
    best = d if best is None else np.minimum(best, d)
  return best


def _rects_distance(p, q):
  """Euclidean distance of rectangles (..., 6) (0 when they intersect).

  Disjoint convex polygons are nearest at a vertex of one of them, so the distance is the
  smallest corner-to-rectangle distance either way.
  """
  lon, lat, c, s = _frame(p, q)
  phl, phw, qhl, qhw = p[..., 4], p[..., 5], q[..., 4], q[..., 5]
  d = np.minimum(
    _corner_distance(lon, lat, c, s, phl, phw, qhl, qhw),
    _corner_distance(lon * c + lat * s, lat * c - lon * s, c, -s, qhl, qhw, phl, phw),
  )
  return np.where(_rects_intersect(p, q), 0.0, d)


def _candidates(seg: _Segments, reach: np.ndarray, width: np.ndarray, box0: np.ndarray):
  """Static lists of the vehicles whose occupancy can ever meet a vehicle's corridor."""
  n = len(reach)
  out = []
  for i in range(n):
    ci = seg.count[i]
    a_i, b_i = seg.a[i, :ci], seg.a[i, :ci] + seg.ab[i, :ci]
    near = []
    for j in range(n):
      if j == i:
        continue
      cj = seg.count[j]
      pts = np.concatenate([seg.a[j, :cj], seg.a[j, :cj] + seg.ab[j, :cj], box0[j : j + 1, :2]])
      d_pts = _points_to_polyline(pts, a_i, b_i).min()
      d_rev = _points_to_polyline(
        np.concatenate([a_i, b_i]), seg.a[j, :cj], seg.a[j, :cj] + seg.ab[j, :cj]
      ).min()
      crossing = geometry.segments_intersect(
        a_i[:, None], b_i[:, None], seg.a[j, None, :cj], (seg.a[j, :cj] + seg.ab[j, :cj])[None]
      ).any()
      gap = 0.0 if crossing else min(d_pts, d_rev)
      # Margin: boxes sit on the unsimplified path, within the tolerance of these segments.
      if gap <= width[i] / 2 + reach[j] + 2 * GEOMETRY_TOLERANCE:
        near.append(j)
    out.append(np.asarray(near, dtype=int))
  return out


def _points_to_polyline(pts, a, b):
  ab = b - a
  l2 = np.maximum((ab**2).sum(-1), 1e-300)
  t = np.clip(((pts[:, None] - a[None]) * ab[None]).sum(-1) / l2, 0.0, 1.0)
  return np.linalg.norm(pts[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(-1)


def simulate(cache, ego_states: np.ndarray, config: ReactiveConfig = ReactiveConfig()):
  """Reactive traffic for each ego rollout.

  Args:
    cache: MetricCache with the idm_* arrays.
    ego_states: (R, T, 11) simulated ego states.

  Returns:
    boxes (R, T, A, 5), velocity (R, T, A, 2), valid (R, T, A).

  Raises:
    ValueError: naming the token when the cache has no reactive-traffic arrays (rebuild it).
  """
  if cache.idm_mode is None:
    raise ValueError(
      f"token {cache.token}: metric cache has no reactive-traffic arrays; delete it and rebuild "
      "it with this version, or score with traffic='log_replay'"
    )
  r, t = ego_states.shape[:2]
  a = cache.agent_boxes.shape[1]
  raw_valid = cache.agent_valid_raw[:t]
  boxes = np.broadcast_to(cache.agent_boxes[:t], (r, t, a, 5)).copy()
  vel = np.broadcast_to(cache.agent_velocity[:t], (r, t, a, 2)).copy()
  valid = np.broadcast_to(raw_valid, (r, t, a)).copy()
  mode = cache.idm_mode
  vehicle = mode != MODE_REPLAY
  valid[:, 1:, vehicle] = False
  idm = np.flatnonzero(mode == MODE_IDM)
  parked = np.flatnonzero(cache.idm_parked & vehicle & raw_valid[0] & (mode != MODE_IDM))
  box0 = cache.agent_boxes[0]
  if len(idm) == 0:
    if len(parked):
      boxes[:, 1:, parked] = box0[parked]
      vel[:, 1:, parked] = cache.agent_velocity[0, parked]
      valid[:, 1:, parked] = True
    return boxes, vel, valid
  c = config
  n = len(idm)
  paths = cache.idm_path[idm]
  cum = np.stack([_arc(p[:, :2]) for p in paths])
  end = cum[:, -1]
  length = cache.idm_box[idm, 3]
  width = cache.idm_box[idm, 4]
  half_w = width / 2
  seg = _segments(paths, cum)
  # Farthest any point of a vehicle's occupancy gets from its path: box corners or the buffer.
  reach = np.maximum(np.hypot(length / 2, width / 2), width / 2)
  cand = _candidates(seg, reach, width, cache.idm_box[idm])
  prog = np.broadcast_to(cache.idm_progress[idm], (r, n)).copy()
  v = np.broadcast_to(cache.idm_speed[idm], (r, n)).copy()
  target = cache.idm_target_velocity[idm]
  active = np.ones((r, n), dtype=bool)
  approach = 2.0 * np.sqrt(c.accel_max * c.decel_max)
  pose = _pose_at(paths, cum, np.minimum(prog, end))  # to_se2 of every vehicle
  # Occupancy pieces: slot n is the ego; piece 0 the box, pieces 1.. the buffered path segments.
  n_seg = seg.lo.shape[1]
  occ = np.zeros((r, n + 1, 1 + n_seg, 6))
  occ_on = np.zeros((r, n + 1, 1 + n_seg), dtype=bool)
  occ[:, :n, 0] = _box_rect(cache.idm_box[idm])
  occ_on[:, :n, 0] = True
  occ_on[:, n, 0] = True
  ego_dims = np.broadcast_to([PACIFICA.length, PACIFICA.width], (r, 2))
  rows = np.arange(r)
  for step in range(1, t):
    ego = ego_states[:, step - 1]
    # NAVSIM builds this ego footprint with the rear axle as the box centre.
    occ[:, n, 0] = _box_rect(np.concatenate([ego[:, :3], ego_dims], -1))
    far = np.hypot(pose[..., 0] - ego[:, None, 0], pose[..., 1] - ego[:, None, 1]) > c.radius
    active &= ~far
    occ_on[:, :n] &= active[..., None]
    ego_speed = np.hypot(ego[:, 3], ego[:, 4])
    for i in range(n):
      live = active[:, i]
      if not live.any():
        continue
      slots = np.append(cand[i], n)
      bounded = np.minimum(prog[:, i], end[i])
      at_end = bounded >= end[i]
      lo = np.where(at_end, seg.last_lo[i], bounded)
      corridor, cor_on = _clip_rects(seg, [i], lo[:, None], np.full((r, 1), end[i]), half_w[[i]])
      corridor, cor_on = corridor[:, 0], cor_on[:, 0]  # (R, S, 6)
      other, other_on = occ[:, slots], occ_on[:, slots]  # (R, J, P, 6)
      meet = _rects_intersect(corridor[:, None, :, None], other[:, :, None])
      hit = (meet & cor_on[:, None, :, None] & other_on[:, :, None]).any((-1, -2))  # (R, J)
      dist = np.full(hit.shape, np.inf)
      hr, hj = np.nonzero(hit)
      if len(hr):
        own, own_on = occ[hr, i], occ_on[hr, i]  # (H, P, 6)
        d = _rects_distance(own[:, :, None], other[hr, hj][:, None])
        ok = own_on[:, :, None] & other_on[hr, hj][:, None]
        dist[hr, hj] = np.where(ok, d, np.inf).min((-1, -2))
      has_lead = hit.any(-1)
      jj = np.argmin(dist, axis=-1)
      lead_slot = slots[jj]
      is_ego = lead_slot == n
      js = np.minimum(lead_slot, n - 1)
      head = pose[:, i, 2]
      lead_speed = np.where(is_ego, ego_speed, v[rows, js])
      lead_head = np.where(is_ego, ego[:, 2], pose[rows, js, 2])
      lead_v = np.where(has_lead, lead_speed * np.cos(lead_head - head), 0.0)
      gap = np.where(has_lead, dist[rows, jj], end[i] - prog[:, i])
      rear = np.where(has_lead, 0.0, length[i] / 2)
      vi = v[:, i]
      s_star = c.min_gap_to_lead_agent + vi * c.headway_time + vi * (vi - lead_v) / approach
      s_alpha = np.maximum(gap - rear, c.min_gap_to_lead_agent)
      acc = c.accel_max * (1.0 - (vi / target[i]) ** c.exponent - (s_star / s_alpha) ** 2)
      acc = np.clip(acc, -c.decel_max, c.accel_max)
      prog[:, i] = np.where(live, prog[:, i] + c.dt * vi, prog[:, i])
      v[:, i] = np.where(live, np.maximum(vi + c.dt * acc, 0.0), vi)
      pose[:, i] = _pose_at(paths[[i]], cum[[i]], np.minimum(prog[:, [i]], end[i]))[:, 0]
      # Projected footprint: the box and the buffered path up to speed x headway ahead.
      f_lo = np.clip(prog[:, i] - length[i] / 2, 0.0, end[i])
      f_hi = np.clip(prog[:, i] + length[i] / 2 + v[:, i] * c.headway_time, 0.0, end[i])
      same = f_hi <= f_lo
      f_lo, f_hi = (
        np.where(same & (f_lo > 0), seg.last_lo[i], np.where(same, 0.0, f_lo)),
        np.where(same & (f_lo > 0), end[i], np.where(same, seg.first_hi[i], f_hi)),
      )
      rects, rects_on = _clip_rects(seg, [i], f_lo[:, None], f_hi[:, None], half_w[[i]])
      occ[:, i, 0] = _box_rect(
        np.concatenate([pose[:, i], np.broadcast_to([length[i], width[i]], (r, 2))], -1)
      )
      occ[:, i, 1:] = rects[:, 0]
      occ_on[:, i, 0] = live
      occ_on[:, i, 1:] = rects_on[:, 0] & live[:, None]
    cur = np.concatenate([pose, np.broadcast_to(np.stack([length, width], -1), (r, n, 2))], -1)
    boxes[:, step][:, idm] = cur
    vel[:, step][:, idm] = v[..., None] * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
    valid[:, step][:, idm] = active
    if len(parked):
      # Standing vehicles are added where they do not touch a simulated vehicle.
      pc = geometry.box_corners(*np.moveaxis(box0[parked], -1, 0))  # (Q, 4, 2)
      ac = geometry.box_corners(*np.moveaxis(cur, -1, 0))  # (R, N, 4, 2)
      hit = geometry.boxes_intersect(pc[None, :, None], ac[:, None]) & active[:, None]
      show = ~hit.any(-1)
      boxes[:, step][:, parked] = np.where(show[..., None], box0[parked], boxes[:, step][:, parked])
      vel[:, step][:, parked] = np.where(
        show[..., None], cache.agent_velocity[0, parked], vel[:, step][:, parked]
      )
      valid[:, step][:, parked] = show
  return boxes, vel, valid
