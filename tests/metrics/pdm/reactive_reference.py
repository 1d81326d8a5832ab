"""Reference implementations of the reactive IDM traffic for `reactive.simulate` tests and bench.

`sequential_numpy` is the loop-per-vehicle numpy implementation that `reactive.simulate`
replaced (vehicles one by one in order, exact rectangle geometry, static candidate pruning); the
jitted version must reproduce its results to rounding. `shapely_reference` follows NAVSIM's
algorithm with shapely polygons, one rollout and one vehicle at a time (no buffer joins), as an
independent check of the semantics and a stand-in for the official speed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drivefuture_jax.metrics.pdm import geometry
from drivefuture_jax.metrics.pdm.reactive import (
  GEOMETRY_TOLERANCE,
  MODE_IDM,
  MODE_REPLAY,
  ReactiveConfig,
  _arc,
  _simplify,
)
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

_EPS = 1e-9
C = ReactiveConfig()


# Angle wrapping and box corners are written out here, deliberately independent of
# drivefuture_jax.geometry, so that a change there cannot move the reference along with it.
def _box_corners(x, y, heading, length, width):
  """(..., 4, 2) corners front-left, rear-left, rear-right, front-right of broadcastable boxes."""
  x, y, heading, length, width = np.broadcast_arrays(x, y, heading, length, width)
  c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
  lon = np.stack([length, -length, -length, length], -1) / 2.0
  lat = np.stack([width, width, -width, -width], -1) / 2.0
  return np.stack([x[..., None] + lon * c - lat * s, y[..., None] + lon * s + lat * c], -1)


def idm_speed(v, gap, lead_v, rear, target=10.0):
  """One forward Euler IDM step of speed v with the default config."""
  s_star = C.min_gap_to_lead_agent + v * C.headway_time + v * (v - lead_v) / (2 * np.sqrt(2.0))
  s_alpha = max(gap - rear, C.min_gap_to_lead_agent)
  acc = C.accel_max * (1 - (v / target) ** 4 - (s_star / s_alpha) ** 2)
  return max(v + C.dt * float(np.clip(acc, -C.decel_max, C.accel_max)), 0.0)


def shapely_reference(cache, ego_states):
  """NAVSIM's reactive traffic with shapely, one rollout and one vehicle at a time (no joins)."""
  import shapely
  from shapely.geometry import LineString, Polygon

  idm = [int(i) for i in np.flatnonzero(cache.idm_mode == MODE_IDM)]
  paths = {i: cache.idm_path[i] for i in idm}
  cum = {
    i: np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
    for i, p in paths.items()
  }
  size = {i: cache.idm_box[i, 3:5] for i in idm}

  def pose(i, s):
    s = min(max(s, 0.0), cum[i][-1])
    p = paths[i]
    return (
      np.interp(s, cum[i], p[:, 0]),
      np.interp(s, cum[i], p[:, 1]),
      np.interp(s, cum[i], np.unwrap(p[:, 2])),
    )

  def box(x, y, h, ln, wd):
    return Polygon(_box_corners(x, y, h, ln, wd))

  def line(i, a, b):
    a, b = min(max(a, 0.0), cum[i][-1]), min(max(b, 0.0), cum[i][-1])
    if a >= cum[i][-1]:
      a = cum[i][-2]
    inner = [tuple(paths[i][k, :2]) for k in range(len(cum[i])) if a < cum[i][k] < b]
    return LineString([pose(i, a)[:2], *inner, pose(i, b)[:2]])

  out = []
  for states in ego_states:
    prog = {i: float(cache.idm_progress[i]) for i in idm}
    vel = {i: float(cache.idm_speed[i]) for i in idm}
    occ = {i: box(*cache.idm_box[i]) for i in idm}
    agents = list(idm)
    steps = [{i: (*pose(i, prog[i]), vel[i]) for i in agents}]
    for k in range(1, ego_states.shape[1]):
      e = states[k - 1]
      occ["ego"] = box(e[0], e[1], e[2], PACIFICA.length, PACIFICA.width)
      for i in list(agents):
        x, y, _ = pose(i, prog[i])
        if np.hypot(x - e[0], y - e[1]) > C.radius:
          agents.remove(i)
          occ.pop(i)
      for i in agents:
        ln, wd = size[i]
        corridor = line(i, prog[i], cum[i][-1]).buffer(wd / 2, cap_style="flat")
        hits = [(key, g) for key, g in occ.items() if key != i and g.intersects(corridor)]
        h_i = pose(i, prog[i])[2]
        if hits:
          d = [occ[i].distance(g) for _, g in hits]
          key = hits[int(np.argmin(d))][0]
          if key == "ego":
            lead_v = np.hypot(e[3], e[4]) * np.cos(e[2] - h_i)
          else:
            lead_v = vel[key] * np.cos(pose(key, prog[key])[2] - h_i)
          new_v = idm_speed(vel[i], min(d), lead_v, 0.0, cache.idm_target_velocity[i])
        else:
          rest = cum[i][-1] - prog[i]
          new_v = idm_speed(vel[i], rest, 0.0, ln / 2, cache.idm_target_velocity[i])
        prog[i] += C.dt * vel[i]
        vel[i] = new_v
        foot = line(i, prog[i] - ln / 2, prog[i] + ln / 2 + vel[i] * C.headway_time)
        here = box(*pose(i, prog[i]), ln, wd)
        occ[i] = shapely.union(foot.buffer(wd / 2, cap_style="flat"), here)
      steps.append({i: (*pose(i, prog[i]), vel[i]) for i in agents})
    out.append(steps)
  return out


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
  # InterpolatedPath interpolates the unwrapped heading, i.e. the short way between vertices
  # (nuPlan's principal_value, written out: see _box_corners).
  dh = (p1[..., 2] - p0[..., 2] + np.pi) % (2 * np.pi) - np.pi
  return np.concatenate([xy, (p0[..., 2] + w * dh)[..., None]], -1)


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


def sequential_numpy(cache, ego_states: np.ndarray, config: ReactiveConfig = C):
  """Reactive traffic for each ego rollout (`reactive.simulate`'s results).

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
      pc = _box_corners(*np.moveaxis(box0[parked], -1, 0))  # (Q, 4, 2)
      ac = _box_corners(*np.moveaxis(cur, -1, 0))  # (R, N, 4, 2)
      hit = geometry.boxes_intersect(pc[None, :, None], ac[:, None]) & active[:, None]
      show = ~hit.any(-1)
      boxes[:, step][:, parked] = np.where(show[..., None], box0[parked], boxes[:, step][:, parked])
      vel[:, step][:, parked] = np.where(
        show[..., None], cache.agent_velocity[0, parked], vel[:, step][:, parked]
      )
      valid[:, step][:, parked] = show
  return boxes, vel, valid
