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

The map work happens once in `idm_arrays` at cache build time. `simulate` runs one jitted float64
XLA program (`_rollouts`): a scan over the steps holding a loop over the vehicles (in order, as
NAVSIM), each update vectorised over the R ego rollouts. Each vehicle tests only the ego and the
vehicles whose paths ever come within reach of its corridor (a static list, padded and masked),
and on paths of many segments (curved lanes) each footprint segment only the corridor segments
whose buffers can touch it (static lists of segment pairs, pruned by bounding boxes, then exact
segment distances), so the tests grow with the segments, not segments x segments. Distances are
measured to the first two candidates meeting the corridor, to all only in the rare steps where a
rollout has more; both are exact.
A projected footprint occupies a window of W consecutive path segments, W bounded by the longest
footprint (speeds never exceed max(initial, target + one step of acceleration)); a run whose
footprint needed more is redone with twice the window, so the bound only decides speed. Vehicle
count, candidates, segments, path vertices and rollouts are padded to powers of two (rollouts
beyond 8 to multiples of 8), so scenes share compiled programs.

Shapes: R ego rollouts, T = 41 steps, A agents, N simulated vehicles (NP padded), M path vertices,
S segments, K candidate slots, P = 1 + W occupancy pieces (box, then footprint segments).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import shapely
from jax import lax

from drivefuture_jax.geometry import box_corners, principal_value
from drivefuture_jax.metrics.pdm import geometry
from drivefuture_jax.metrics.pdm.simulation import PACIFICA
from drivefuture_jax.metrics.pdm.submetrics import ego_coords

MODE_REPLAY = 0  # not a vehicle: log replay
MODE_IDM = 1  # vehicle on a baseline path
MODE_OFF_PATH = 2  # vehicle without a path (replayed standing or dropped)
GEOMETRY_TOLERANCE = 0.01  # m, path simplification of the buffered corridors and footprints
HEADING_LOOKAHEAD = 0.5  # m, `NuPlanPolylineMapObject` distance_for_heading_estimation
_EPS = 1e-9
_FEW_LEADERS = 2  # candidates meeting a corridor whose distances a rollout measures alone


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


def nearest_poses(line: np.ndarray, points: np.ndarray):
  """`nearest_pose` of several points on one polyline at once, bit for bit the same.

  Args:
    line: (M, 2) vertices; points: (V, 2).

  Returns:
    arc lengths (V,), nearest points (V, 2), headings (V,), distances (V,).
  """
  a, b = line[:-1], line[1:]
  ab = b - a
  l2 = (ab**2).sum(-1)
  rel = points[:, None, :] - a[None]  # (V, M - 1, 2)
  t = np.clip((rel * ab).sum(-1) / np.maximum(l2, 1e-300), 0.0, 1.0)
  t = np.where(l2 > 0, t, 0.0)
  q = a + t[..., None] * ab
  d = np.linalg.norm(q - points[:, None, :], axis=-1)
  i = np.argmin(d, axis=-1)
  rows = np.arange(len(points))
  cum = _arc(line)
  s = cum[i] + t[rows, i] * np.sqrt(l2[i])
  end = cum[-1]

  def at(dist):
    dist = np.minimum(np.maximum(dist, 0.0), end)
    return np.stack([np.interp(dist, cum, line[:, 0]), np.interp(dist, cum, line[:, 1])], -1)

  p1, p2, p0 = at(s), at(s + HEADING_LOOKAHEAD), at(s - HEADING_LOOKAHEAD)
  same = np.all(p1 == p2, axis=-1)
  tail = np.where(same[:, None], p0, p1)
  head = np.where(same[:, None], p1, p2)
  h = np.arctan2(head[:, 1] - tail[:, 1], head[:, 0] - tail[:, 0])
  return s, p1, h, d[rows, i]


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
    lanes: `cache_builder.MapPolygon`s of kind "lane" / "lane_connector".
    intersections: shapely polygons of the intersections.
    lane_paths: lane id -> (M, 3) baseline path; speed_limits: lane id -> m/s or None.

  Returns:
    dict of idm_mode (A,) int8, idm_path (A, M, 3) (padded with the last vertex),
    idm_path_length (A,), idm_progress (A,), idm_speed (A,), idm_target_velocity (A,),
    idm_box (A, 5) snapped boxes, idm_parked (A,) bool (replayed standing when not simulated).
  """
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
  snaps = []  # (vehicle, snapped box, lane id, progress, speed) in the order of `todo`
  ego_speed = float(np.hypot(ego_state[3], ego_state[4]))
  # Lanes each vehicle may snap to: those holding it, or the connectors holding it inside an
  # intersection.
  cands = []
  for col in range(len(todo)):
    in_lane = holds[:, col] & is_lane
    if in_lane.any():
      cands.append(np.flatnonzero(in_lane))
    elif in_inter[col]:
      cands.append(np.flatnonzero(holds[:, col] & ~is_lane))
    else:
      cands.append(np.zeros(0, dtype=int))
  # Every vehicle projected on each of its candidate lanes, one batch per lane:
  # projections[lane][vehicle column] = (arc length, point, heading, distance).
  projections = {}
  for c in sorted({int(c) for cand in cands for c in cand}):
    cols = [col for col, cand in enumerate(cands) if c in cand]
    s, q, h, dev = nearest_poses(lane_paths[lane_rows[c].id][:, :2], boxes0[todo[cols], :2])
    projections[c] = {
      col: (float(s[j]), q[j], float(h[j]), float(dev[j])) for j, col in enumerate(cols)
    }
  for col, i in enumerate(todo):
    raw = float(np.hypot(*velocity0[i]))
    stationary = bool(raw < config.parked_speed)  # NaN velocities are not stationary
    v = raw if np.all(np.isfinite(velocity0[i])) else ego_speed
    in_lane = holds[:, col] & is_lane
    cand = cands[col]
    in_lane_layer = bool(in_lane.any() or in_inter[col])
    if len(cand) == 0:
      parked[i] = stationary and not in_lane_layer
      continue
    proj = [projections[c][col] for c in cand]
    k = int(np.argmin([abs(p[2] - boxes0[i, 2]) for p in proj]))
    s, q, h, dev = proj[k]
    if dev > config.idm_snap_threshold:
      parked[i] = True
      continue
    box = np.array([q[0], q[1], h, boxes0[i, 3], boxes0[i, 4]])
    snaps.append((i, box, lane_rows[cand[k]].id, s, v))
  # A snapped box is kept unless it meets the ego or a box kept before it (vehicles in order):
  # one pairwise test matrix, then the sequential acceptance.
  if snaps:
    corners = box_corners(*np.stack([b for _, b, _, _, _ in snaps]).T)
    meets = geometry.boxes_intersect(corners[:, None], corners[None, :])
    meets_ego = geometry.boxes_intersect(corners, ego_box[None])
  kept: list[int] = []
  rails = {}  # lane id -> (IDM path, its length): vehicles on one lane share them
  for a, (i, box, lid, s, v) in enumerate(snaps):
    if meets_ego[a] or meets[a, kept].any():
      continue
    kept.append(a)
    if lid not in rails:
      path = idm_path(lane_paths[lid])
      rails[lid] = (path, float(_arc(path[:, :2])[-1]))
    path_list[i], length[i] = rails[lid]
    mode[i] = MODE_IDM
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
  norm: np.ndarray  # (N, S) length
  lo: np.ndarray  # (N, S) progress of the segment start on the IDM path (inf when padding)
  hi: np.ndarray  # (N, S)
  count: np.ndarray  # (N,)
  first_hi: np.ndarray  # (N,) progress of the path's second vertex
  last_lo: np.ndarray  # (N,) progress of the path's second-last vertex


def _segments(paths: np.ndarray, cum: np.ndarray) -> _Segments:
  n = paths.shape[0]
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
  norm = np.linalg.norm(ab, axis=-1)
  u = np.where(norm[..., None] > 0, ab / np.maximum(norm[..., None], 1e-300), [1.0, 0.0])
  return _Segments(a, ab, u, norm, lo, hi, count, first_hi, last_lo)


def _point_segment_distance(p, a, b):
  """Distances (...) of points p to segments a-b (..., 2 each)."""
  ab = b - a
  l2 = np.maximum((ab**2).sum(-1), 1e-300)
  rel = p - a
  t = np.clip((rel * ab).sum(-1) / l2, 0.0, 1.0)
  return np.linalg.norm(rel - t[..., None] * ab, axis=-1)


def _candidates(seg: _Segments, reach: np.ndarray, width: np.ndarray, centre: np.ndarray):
  """Which vehicles can meet which corridors, and which segment pairs can meet at all.

  Returns:
    near (N, N): whether vehicle j's occupancy can ever meet vehicle i's corridor (row i);
    pairs (Q, 4) int rows (i, j, s, t): segment s of i's path and segment t of j's path whose
    buffers (by the widths / 2) can touch. Corridor pieces and footprint pieces lie in these
    buffers, so no other pair of pieces intersects.
  """
  n, s = seg.lo.shape
  on = np.arange(s)[None] < seg.count[:, None]  # (N, S)
  a, b = seg.a, seg.a + seg.ab
  # Axis-aligned bounds of the segments: their gap bounds the Euclidean distance from below.
  box_lo = np.where(on[..., None], np.minimum(a, b), np.inf)
  box_hi = np.where(on[..., None], np.maximum(a, b), -np.inf)
  # Margin: boxes sit on the unsimplified path, within the tolerance of these segments.
  limit = width[:, None] / 2 + reach[None] + 2 * GEOMETRY_TOLERANCE  # (N, N)
  grow = limit.max()  # the bounds of i's segments grown by the largest limit
  near = np.zeros((n, n), dtype=bool)
  pairs = []
  # Rows of vehicles i per pass: all at once for short paths, bounded memory for long ones.
  step = max(1, (1 << 20) // max(n * s * s, 1))
  for i0 in range(0, n, step):
    rows = slice(i0, min(i0 + step, n))
    lo_i, hi_i = box_lo[rows, :, None, None] - grow, box_hi[rows, :, None, None] + grow
    lo_j, hi_j = box_lo[None, None], box_hi[None, None]
    close = (lo_j[..., 0] <= hi_i[..., 0]) & (lo_i[..., 0] <= hi_j[..., 0])
    close &= (lo_j[..., 1] <= hi_i[..., 1]) & (lo_i[..., 1] <= hi_j[..., 1])  # (I, S, N, S)
    ii, ss, jj, tt = np.nonzero(close)
    ii += i0
    a_i, b_i, a_j, b_j = a[ii, ss], b[ii, ss], a[jj, tt], b[jj, tt]
    d = np.minimum(
      np.minimum(_point_segment_distance(a_j, a_i, b_i), _point_segment_distance(b_j, a_i, b_i)),
      np.minimum(_point_segment_distance(a_i, a_j, b_j), _point_segment_distance(b_i, a_j, b_j)),
    )
    d = np.where(geometry.segments_intersect(a_i, b_i, a_j, b_j), 0.0, d)
    gap_ij = np.full((n, n), np.inf)
    np.minimum.at(gap_ij, (ii, jj), d)
    d_centre = _point_segment_distance(centre[None, :, None, :2], a[rows, None], b[rows, None])
    d_centre = np.where(on[rows, None], d_centre, np.inf).min(-1)  # (I, N)
    near[rows] = np.minimum(gap_ij[rows], d_centre) <= limit[rows]
    touch = (d <= width[ii] / 2 + width[jj] / 2 + 1e-6) & near[ii, jj] & (ii != jj)
    pairs.append(np.stack([ii[touch], jj[touch], ss[touch], tt[touch]], -1))
  np.fill_diagonal(near, False)
  return near, np.concatenate(pairs).astype(np.int64)


def _window(seg: _Segments, reach_ahead: np.ndarray) -> int:
  """Most segments a projected footprint can span: its progress range is at most reach_ahead."""
  best = 1
  for j, cnt in enumerate(seg.count):
    lo, hi = seg.lo[j, :cnt], seg.hi[j, :cnt]
    # A range starting just before the end of segment k reaches up to hi[k] + reach_ahead.
    last = np.searchsorted(lo, hi + reach_ahead[j], side="left")
    best = max(best, int((last - np.arange(cnt)).max()))
  return best


def _bucket(k: int, least: int = 1) -> int:
  """Padded size: the next power of two, so scenes share few compiled shapes."""
  return max(least, 1 << max(int(k) - 1, 0).bit_length())


def _rollout_bucket(r: int) -> int:
  return _bucket(r) if r <= 8 else -(-r // 8) * 8


# Array code of the per-vehicle update (jnp, float64), vehicles on the leading axis.


def _box_rect(pose, length, width):
  """Poses (..., 3) with scalar length and width -> rectangles (..., 6)."""
  ones = jnp.ones_like(pose[..., :1])
  return jnp.concatenate(
    [
      pose[..., :2],
      jnp.cos(pose[..., 2:3]),
      jnp.sin(pose[..., 2:3]),
      ones * (length / 2),
      ones * (width / 2),
    ],
    -1,
  )


def _clip_rects(a, ab, u, norm, s_lo, s_hi, lo, hi, half_width):
  """Path segments (..., S) clipped to progress [lo, hi] (R,), widened by half_width.

  Returns:
    rects (R, S, 6) as (cx, cy, ux, uy, half length, half width), on (R, S).
  """
  a_lo = jnp.maximum(lo[:, None], s_lo)
  a_hi = jnp.minimum(hi[:, None], s_hi)
  on = a_hi > a_lo
  finite = jnp.isfinite(s_lo)
  base = jnp.where(finite, s_lo, 0.0)
  span = jnp.maximum(jnp.where(finite, jnp.where(finite, s_hi, 1.0) - base, 1.0), 1e-300)
  f0 = jnp.where(on, (jnp.where(on, a_lo, 0.0) - base) / span, 0.0)
  f1 = jnp.where(on, (jnp.where(on, a_hi, 0.0) - base) / span, 0.0)
  centre = a + 0.5 * (f0 + f1)[..., None] * ab
  half = 0.5 * (f1 - f0) * norm
  u = jnp.broadcast_to(u, centre.shape)
  hw = jnp.broadcast_to(half_width, half.shape)
  return jnp.concatenate([centre, u, half[..., None], hw[..., None]], -1), on


def _frame(p, q):
  """q's centre and axes in p's frame: along, across, cos and sin of the heading difference."""
  dx, dy = q[..., 0] - p[..., 0], q[..., 1] - p[..., 1]
  pux, puy, qux, quy = p[..., 2], p[..., 3], q[..., 2], q[..., 3]
  return dx * pux + dy * puy, dy * pux - dx * puy, pux * qux + puy * quy, pux * quy - puy * qux


def _sat(lon, lat, c, s, phl, phw, qhl, qhw):
  """Separating-axis test in p's frame; touching rectangles intersect."""
  ac, as_ = jnp.abs(c), jnp.abs(s)
  # p's axes, then q's (the centre offset rotated by the heading difference).
  ok = jnp.abs(lon) <= phl + qhl * ac + qhw * as_ + _EPS
  ok &= jnp.abs(lat) <= phw + qhl * as_ + qhw * ac + _EPS
  ok &= jnp.abs(lon * c + lat * s) <= qhl + phl * ac + phw * as_ + _EPS
  ok &= jnp.abs(lat * c - lon * s) <= qhw + phl * as_ + phw * ac + _EPS
  return ok


def _rects_intersect(p, q):
  """Separating-axis test of rectangles (..., 6)."""
  return _sat(*_frame(p, q), p[..., 4], p[..., 5], q[..., 4], q[..., 5])


def _corner_distance2(lon, lat, c, s, phl, phw, qhl, qhw):
  """Smallest squared distance of q's corners to rectangle p, in p's frame."""
  best = None
  for sl, sw in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
    x = lon + sl * qhl * c - sw * qhw * s
    y = lat + sl * qhl * s + sw * qhw * c
    dx, dy = jnp.maximum(jnp.abs(x) - phl, 0.0), jnp.maximum(jnp.abs(y) - phw, 0.0)
    d = dx * dx + dy * dy
    best = d if best is None else jnp.minimum(best, d)
  return best


def _rects_distance(p, q):
  """Euclidean distance of rectangles (..., 6) (0 when they intersect).

  Disjoint convex polygons are nearest at a vertex of one of them, so the distance is the
  smallest corner-to-rectangle distance either way.
  """
  lon, lat, c, s = _frame(p, q)
  phl, phw, qhl, qhw = p[..., 4], p[..., 5], q[..., 4], q[..., 5]
  d2 = jnp.minimum(
    _corner_distance2(lon, lat, c, s, phl, phw, qhl, qhw),
    _corner_distance2(lon * c + lat * s, lat * c - lon * s, c, -s, qhl, qhw, phl, phw),
  )
  return jnp.where(_sat(lon, lat, c, s, phl, phw, qhl, qhw), 0.0, jnp.sqrt(d2))


def _pose_at(path, cum, s, m):
  """Poses (R, 3) at arc lengths s (R,) along one path (M, 3) with cum (M,).

  m is the cache's path length: the segment index stops at m - 2 as on the unpadded paths.
  """
  idx = jnp.clip((cum[None] <= s[:, None]).sum(-1) - 1, 0, m - 2)
  c0 = cum[idx]
  seg = jnp.maximum(cum[idx + 1] - c0, 1e-12)
  w = jnp.clip((s - c0) / seg, 0.0, 1.0)
  p0, p1 = path[idx], path[idx + 1]
  xy = p0[:, :2] + w[:, None] * (p1[:, :2] - p0[:, :2])
  # InterpolatedPath interpolates the unwrapped heading, i.e. the short way between vertices.
  dh = principal_value(p1[:, 2] - p0[:, 2])
  return jnp.concatenate([xy, (p0[:, 2] + w * dh)[:, None]], -1)


@functools.partial(jax.jit, static_argnames=("config", "window"))
def _rollouts(ego, n, m, v0, prog0, box0, paths, cum, seg, cand, cand_on, meets, *, config, window):
  """Steps 1 ... T - 1 of the IDM vehicles for each rollout.

  Args:
    ego: (T, R, 11) ego states; n: number of vehicles (rows beyond are padding).
    m: vertices per path in the cache (rows beyond are padding).
    v0, prog0: (NP,) initial speeds and progress; box0: (NP, 5) snapped boxes.
    paths: (NP, M, 3); cum: (NP, M) arc lengths.
    seg: dict of per-vehicle arrays: segment a, ab, u (NP, S + window + 1, 2), norm, lo, hi
      (NP, S + window + 1), end, first_hi, last_lo, length, width, target (NP,).
    cand: (NP, K) occupancy slots each vehicle tests (NP is the ego), cand_on (NP, K).
    meets: (NP, K, S + window + 1, L) for each candidate slot and segment of its path the
      segments of the vehicle's corridor that can meet it (S: none).
    window: footprint segments stored per vehicle (W).

  Returns:
    pose (T - 1, NP, R, 3), speed (T - 1, NP, R), active (T - 1, NP, R), and whether a
    footprint needed more than `window` segments (then the results are not valid).
  """
  c = config
  n_pad, r = v0.shape[0], ego.shape[1]
  n_seg = seg["lo"].shape[1] - window - 1
  approach = 2.0 * jnp.sqrt(c.accel_max * c.decel_max)
  rows = jnp.arange(r)
  end, length, width = seg["end"], seg["length"], seg["width"]
  start = jnp.broadcast_to(jnp.minimum(prog0, end)[:, None], (n_pad, r))
  pose = jax.vmap(_pose_at, in_axes=(0, 0, 0, None))(paths, cum, start, m)
  # Occupancy slots: vehicles then the ego (slot NP); piece 0 the box, pieces 1.. the footprint.
  occ = jnp.zeros((n_pad + 1, r, 1 + window, 6), dtype=pose.dtype)
  occ = occ.at[:n_pad, :, 0].set(
    jax.vmap(_box_rect)(jnp.broadcast_to(box0[:, None, :3], (n_pad, r, 3)), length, width)
  )
  real = jnp.arange(n_pad + 1) < n
  occ_on = jnp.zeros((n_pad + 1, r, 1 + window), dtype=bool)
  occ_on = occ_on.at[:, :, 0].set((real | (jnp.arange(n_pad + 1) == n_pad))[:, None])
  occ_w0 = jnp.zeros((n_pad + 1, r), dtype=jnp.int32)  # path segment of footprint piece 1
  active = jnp.broadcast_to(real[:n_pad, None], (n_pad, r))
  prog = jnp.broadcast_to(prog0[:, None], (n_pad, r))
  v = jnp.broadcast_to(v0[:, None], (n_pad, r))
  win = jnp.arange(window)

  def vehicle(i, carry, e, ego_speed, active):
    prog, v, pose, occ, occ_on, occ_w0, overflow = carry
    at = functools.partial(lax.dynamic_index_in_dim, index=i, keepdims=False)
    sg = {k: at(x) for k, x in seg.items()}
    live, p_i, v_i, own, own_on = at(active), at(prog), at(v), at(occ), at(occ_on)
    half_w = sg["width"] / 2
    bounded = jnp.minimum(p_i, sg["end"])
    lo = jnp.where(bounded >= sg["end"], sg["last_lo"], bounded)
    first = {k: sg[k][:n_seg] for k in ("a", "ab", "u", "norm", "lo", "hi")}
    corridor, cor_on = _clip_rects(
      first["a"],
      first["ab"],
      first["u"],
      first["norm"],
      first["lo"],
      first["hi"],
      lo,
      jnp.broadcast_to(sg["end"], lo.shape),
      half_w,
    )  # (R, S, 6)
    slots = at(cand)
    other = occ[slots]  # (K, R, P, 6)
    other_on = occ_on[slots] & at(cand_on)[:, None, None]
    n_list = meets.shape[-1]
    if n_list < n_seg:
      meet = _rects_intersect(corridor[None], other[:, :, :1])  # (K, R, S): the boxes
      hit = (meet & cor_on[None] & other_on[:, :, :1]).any(-1)  # (K, R)
      # Footprint pieces meet only the corridor segments listed for their path segment.
      seg_of = jnp.minimum(occ_w0[slots][..., None] + win, meets.shape[2] - 1)  # (K, R, W)
      tab = at(meets)  # (K, S + W + 1, L)
      near_seg = tab[jnp.arange(tab.shape[0])[:, None, None], seg_of]  # (K, R, W, L)
      corridor = jnp.concatenate([corridor, jnp.zeros_like(corridor[:, :1])], 1)
      cor_on = jnp.concatenate([cor_on, jnp.zeros_like(cor_on[:, :1])], 1)
      pick = (rows[None, :, None, None], near_seg)
      meet = _rects_intersect(corridor[pick], other[:, :, 1:, None])  # (K, R, W, L)
      hit |= (meet & cor_on[pick] & other_on[:, :, 1:, None]).any((-1, -2))
    else:  # few segments (straight roads): every pair costs less than the lookups
      meet = _rects_intersect(corridor[None, :, :, None], other[:, :, None])  # (K, R, S, P)
      hit = (meet & cor_on[None, :, :, None] & other_on[:, :, None]).any((-1, -2))  # (K, R)

    def nearest(sel=None):
      """Nearest hit candidate among the slot positions sel (H, R), ascending (default all)."""
      if sel is None:
        o, o_on, o_hit = other, other_on, hit
      else:
        o, o_on, o_hit = other[sel, rows], other_on[sel, rows], hit[sel, rows]
      d = _rects_distance(own[None, :, :, None], o[:, :, None])  # (H, R, P, P)
      ok = own_on[None, :, :, None] & o_on[:, :, None]
      dist = jnp.where(o_hit, jnp.where(ok, d, jnp.inf).min((-1, -2)), jnp.inf)
      h = jnp.argmin(dist, axis=0)  # the lowest slot among equally near ones
      return (h.astype(jnp.int32) if sel is None else sel[h, rows]), dist[h, rows]

    n_slots = slots.shape[0]
    if window >= 4 and n_slots > _FEW_LEADERS:
      # Distances only matter for candidates meeting the corridor, rarely more than a few:
      # those are measured alone, all K only when a rollout has more.
      first_hits = jnp.argsort(~hit, axis=0, stable=True)[:_FEW_LEADERS].astype(jnp.int32)
      jj, lead_dist = lax.cond(
        (hit.sum(0) > _FEW_LEADERS).any(), nearest, lambda: nearest(first_hits)
      )
    else:  # short footprints: all K distances cost less than the selection
      jj, lead_dist = nearest()
    has_lead = hit.any(0)
    lead_slot = slots[jj]
    is_ego = lead_slot == n_pad
    js = jnp.minimum(lead_slot, n_pad - 1)
    head = at(pose)[:, 2]
    lead_speed = jnp.where(is_ego, ego_speed, v[js, rows])
    lead_head = jnp.where(is_ego, e[:, 2], pose[js, rows, 2])
    lead_v = jnp.where(has_lead, lead_speed * jnp.cos(lead_head - head), 0.0)
    gap = jnp.where(has_lead, lead_dist, sg["end"] - p_i)
    rear = jnp.where(has_lead, 0.0, sg["length"] / 2)
    s_star = c.min_gap_to_lead_agent + v_i * c.headway_time + v_i * (v_i - lead_v) / approach
    s_alpha = jnp.maximum(gap - rear, c.min_gap_to_lead_agent)
    acc = c.accel_max * (1.0 - (v_i / sg["target"]) ** c.exponent - (s_star / s_alpha) ** 2)
    acc = jnp.clip(acc, -c.decel_max, c.accel_max)
    p_new = jnp.where(live, p_i + c.dt * v_i, p_i)
    v_new = jnp.where(live, jnp.maximum(v_i + c.dt * acc, 0.0), v_i)
    pose_i = _pose_at(at(paths), at(cum), jnp.minimum(p_new, sg["end"]), m)
    # Projected footprint: the box and the buffered path up to speed x headway ahead.
    f_lo = jnp.clip(p_new - sg["length"] / 2, 0.0, sg["end"])
    f_hi = jnp.clip(p_new + sg["length"] / 2 + v_new * c.headway_time, 0.0, sg["end"])
    same = f_hi <= f_lo
    tail = same & (f_lo > 0)
    f_lo, f_hi = (
      jnp.where(tail, sg["last_lo"], jnp.where(same, 0.0, f_lo)),
      jnp.where(tail, sg["end"], jnp.where(same, sg["first_hi"], f_hi)),
    )
    # The footprint's segments start at the first one ending after f_lo.
    w0 = (sg["hi"][None, :n_seg] <= f_lo[:, None]).sum(-1)
    idx = w0[:, None] + win  # (R, W)
    part = {k: sg[k][idx] for k in ("a", "ab", "u", "norm", "lo", "hi")}
    rects, rects_on = _clip_rects(
      part["a"], part["ab"], part["u"], part["norm"], part["lo"], part["hi"], f_lo, f_hi, half_w
    )
    overflow |= (live & (sg["lo"][w0 + window] < f_hi)).any()
    occ_i = jnp.concatenate([_box_rect(pose_i, sg["length"], sg["width"])[:, None], rects], 1)
    on_i = jnp.concatenate([live[:, None], rects_on & live[:, None]], 1)
    put = functools.partial(lax.dynamic_update_index_in_dim, index=i, axis=0)
    return (
      put(prog, p_new),
      put(v, v_new),
      put(pose, pose_i),
      put(occ, occ_i),
      put(occ_on, on_i),
      put(occ_w0, w0.astype(occ_w0.dtype)),
      overflow,
    )

  def step(carry, e):
    prog, v, pose, occ, occ_on, occ_w0, active, overflow = carry
    # NAVSIM builds this ego footprint with the rear axle as the box centre.
    occ = occ.at[n_pad, :, 0].set(_box_rect(e[:, :3], PACIFICA.length, PACIFICA.width))
    far = jnp.hypot(pose[..., 0] - e[None, :, 0], pose[..., 1] - e[None, :, 1]) > c.radius
    active = active & ~far
    occ_on = occ_on.at[:n_pad].set(occ_on[:n_pad] & active[..., None])
    ego_speed = jnp.hypot(e[:, 3], e[:, 4])
    body = functools.partial(vehicle, e=e, ego_speed=ego_speed, active=active)
    prog, v, pose, occ, occ_on, occ_w0, overflow = lax.fori_loop(
      0, n, body, (prog, v, pose, occ, occ_on, occ_w0, overflow)
    )
    return (prog, v, pose, occ, occ_on, occ_w0, active, overflow), (pose, v, active)

  init = (prog, v, pose, occ, occ_on, occ_w0, active, jnp.zeros((), dtype=bool))
  carry, out = lax.scan(step, init, ego[:-1])
  return (*out, carry[-1])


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
  if len(idm) == 0 or t < 2:
    if len(parked) and t > 1:
      boxes[:, 1:, parked] = box0[parked]
      vel[:, 1:, parked] = cache.agent_velocity[0, parked]
      valid[:, 1:, parked] = True
    return boxes, vel, valid
  pose, speed, active = _run(cache, idm, np.asarray(ego_states, dtype=np.float64), config)
  n = len(idm)
  length, width = cache.idm_box[idm, 3], cache.idm_box[idm, 4]
  cur = np.concatenate([pose, np.broadcast_to(np.stack([length, width], -1), (r, t - 1, n, 2))], -1)
  boxes[:, 1:, idm] = cur
  vel[:, 1:, idm] = speed[..., None] * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
  valid[:, 1:, idm] = active
  if len(parked):
    # Standing vehicles are added where they do not touch a simulated vehicle.
    pc = box_corners(*np.moveaxis(box0[parked], -1, 0))  # (Q, 4, 2)
    ac = box_corners(*np.moveaxis(cur, -1, 0))  # (R, T - 1, N, 4, 2)
    hit = geometry.boxes_intersect(pc[:, None], ac[:, :, None]) & active[:, :, None]
    show = ~hit.any(-1)  # (R, T - 1, Q)
    sub = boxes[:, 1:, parked]
    boxes[:, 1:, parked] = np.where(show[..., None], box0[parked], sub)
    sub = vel[:, 1:, parked]
    vel[:, 1:, parked] = np.where(show[..., None], cache.agent_velocity[0, parked], sub)
    valid[:, 1:, parked] = show
  return boxes, vel, valid


def _run(cache, idm, ego_states, config):
  """Padded inputs of `_rollouts`, its call and its outputs (R, T - 1, N, ...) for the vehicles."""
  r, t = ego_states.shape[:2]
  n = len(idm)
  paths = cache.idm_path[idm]
  cum = np.stack([_arc(p[:, :2]) for p in paths])
  end = cum[:, -1]
  length = cache.idm_box[idm, 3]
  width = cache.idm_box[idm, 4]
  seg = _segments(paths, cum)
  # Farthest any point of a vehicle's occupancy gets from its path: box corners or the buffer.
  reach = np.maximum(np.hypot(length / 2, width / 2), width / 2)
  near, pairs = _candidates(seg, reach, width, cache.idm_box[idm])
  speed0 = cache.idm_speed[idm]
  target = cache.idm_target_velocity[idm]
  # Speeds never exceed max(initial, target + one step of acceleration) under IDM.
  v_max = np.maximum(speed0, target + config.dt * config.accel_max)
  window = _bucket(_window(seg, length + v_max * config.headway_time + 1e-6))
  n_pad = _bucket(n, 2)
  k = _bucket(int(near.sum(1).max()) + 1, 2)
  s_pad = _bucket(seg.lo.shape[1])
  m_pad = _bucket(paths.shape[1], 2)
  r_pad = _rollout_bucket(r)
  cand = np.zeros((n_pad, k), dtype=np.int32)
  cand_on = np.zeros((n_pad, k), dtype=bool)
  slot_of = np.zeros((n, n), dtype=np.int64)
  for i in range(n):
    # Ascending agent order, then the ego: ties in distance go to the earliest entry.
    slots = np.append(np.flatnonzero(near[i]), n_pad)
    cand[i, : len(slots)] = slots
    cand_on[i, : len(slots)] = True
    slot_of[i, slots[:-1]] = np.arange(len(slots) - 1)
  # Corridor segments each footprint segment can meet: table (NP, K, segment, L) of corridor
  # segment indices, s_pad (an empty corridor piece) where there are fewer.
  key = np.stack([pairs[:, 0], slot_of[pairs[:, 0], pairs[:, 1]], pairs[:, 3]], -1)
  _, rank, many = np.unique(key, axis=0, return_inverse=True, return_counts=True)
  rank = rank.reshape(-1)
  order = np.argsort(rank, kind="stable")
  start = np.concatenate([[0], np.cumsum(many)])
  col = np.empty(len(pairs), dtype=np.int64)
  col[order] = np.arange(len(pairs)) - start[rank[order]]
  n_list = _bucket(int(many.max()) if len(many) else 1)

  def pad(x, shape, fill=0.0, edge=False):
    out = np.full(shape, fill, dtype=x.dtype)
    out[tuple(slice(0, d) for d in x.shape)] = x
    if edge and shape[1] > x.shape[1]:
      out[: x.shape[0], x.shape[1] :] = x[:, -1:]
    return out

  ego = np.concatenate([ego_states, np.repeat(ego_states[-1:], r_pad - r, 0)], 0)
  ego = np.ascontiguousarray(np.moveaxis(ego, 0, 1))  # (T, R, 11)
  while True:
    s_all = s_pad + window + 1
    meets = np.full((n_pad, k, s_all, n_list), s_pad, dtype=np.int32)
    meets[key[:, 0], key[:, 1], key[:, 2], col] = pairs[:, 2]
    arrays = dict(
      a=pad(seg.a, (n_pad, s_all, 2)),
      ab=pad(seg.ab, (n_pad, s_all, 2)),
      u=pad(seg.u, (n_pad, s_all, 2)),
      norm=pad(seg.norm, (n_pad, s_all)),
      lo=pad(seg.lo, (n_pad, s_all), np.inf),
      hi=pad(seg.hi, (n_pad, s_all), np.inf),
      end=pad(end, (n_pad,)),
      first_hi=pad(seg.first_hi, (n_pad,)),
      last_lo=pad(seg.last_lo, (n_pad,)),
      length=pad(length, (n_pad,)),
      width=pad(width, (n_pad,)),
      target=pad(target, (n_pad,), 1.0),
    )
    # The scorer is host code: small sequential updates run best on the CPU, whatever the default
    # device of the process.
    with jax.enable_x64(True), jax.default_device(jax.devices("cpu")[0]):
      out = _rollouts(
        ego,
        np.int32(n),
        np.int32(paths.shape[1]),
        pad(speed0, (n_pad,)),
        pad(cache.idm_progress[idm], (n_pad,)),
        pad(cache.idm_box[idm], (n_pad, 5)),
        pad(paths, (n_pad, m_pad, 3), edge=True),
        pad(cum, (n_pad, m_pad), edge=True),
        arrays,
        cand,
        cand_on,
        meets,
        config=config,
        window=window,
      )
      pose, speed, active, overflow = jax.device_get(out)
    if not overflow:
      break
    window *= 2  # a footprint spanned more segments than the bound: redo with room
  pose = np.moveaxis(pose[:, :n, :r], 2, 0)  # (R, T - 1, N, 3)
  return pose, np.moveaxis(speed[:, :n, :r], 2, 0), np.moveaxis(active[:, :n, :r], 2, 0)
