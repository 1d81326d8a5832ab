"""PDM-Closed, the reference planner of NAVSIM's metric cache, as NAVSIM builds it.

NAVSIM's `MetricCacheProcessor` runs `PDMClosedPlanner` once per token; its trajectory is the
reference whose progress normalises EP. This module follows NAVSIM's `PDMObservation.update`,
`PDMObjectManager`, `PDMPath`, `PDMGenerator` and `BatchIDMPolicy` (identical in v1.1 and v2):

- Observation: the current frame's objects within 100 m of the ego centre (nearest 50 vehicles,
  25 pedestrians, 10 bicycles, 50 static objects), agents moved at constant speed along their
  heading (reversed when they drive backwards), re-sampled every 0.2 s, plus the polygons of red
  on-route lane connectors; objects the ego overlaps at t = 0 (red lights: that it is within)
  are "collided" and never lead.
- Paths: the centerline and its parallels at -1 m and +1 m (offset along each vertex heading),
  interpolated linearly in (x, y, unwrapped heading) over cumulative vertex distance, distances
  clipped to [1e-5, length].
- Proposals: 3 paths x 5 IDM target speeds (0.2 ... 1.0 of the starting lane's speed limit, or
  of 15 m/s). The leading object is searched every second step among the objects meeting the
  path's driving corridor (the path's vertices from the ego's progress to 5 s at the highest
  target speed, buffered by half the ego width with square caps), ahead in progress of the
  proposal, nearest by polygon distance to the proposal's ego box; a red light leads at speed 0,
  an agent at its speed projected onto the proposal's heading; with nothing ahead, the path end
  leads. IDM integrates with explicit Euler steps (progress with the old speed), the gap clamped
  to the minimum gap, the speed not clamped at 0.

NAVSIM quirks we copy on purpose (the scores must equal the leaderboard's):
- The leading-object array of step 0 is never filled, so the first step (odd, no search) follows
  a lead at progress 0: the ego brakes as hard as IDM allows during the first 0.1 s.
- One leading-object record is reused across the proposals of a path within a step: a field a
  proposal does not set keeps the previous proposal's value (the speed of a red light or of free
  driving, the rear length of an object lead).
- The corridor takes only the path's own vertices inside the distance window (no interpolated
  end points), as `PDMPath.substring`'s fast path does.
- The first pose is the ego's projection onto the path, not the ego pose.

Shapes: C path vertices, P = 15 proposals (path-major), T = 41 proposal poses at 0.1 s (index 0 =
t 0), 51 for the selected trajectory, N observed objects, S forecast samples.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
import shapely.ops

from drivefuture_jax.geometry import (
  along_heading,
  box_corners,
  normalize_angle,
  with_vertex_headings,
)
from drivefuture_jax.metrics.pdm import geometry
from drivefuture_jax.metrics.pdm.metric_cache import OBJECT_CLASSES
from drivefuture_jax.metrics.pdm.simulation import PACIFICA, VehicleParameters


@dataclasses.dataclass(frozen=True, kw_only=True)
class PDMClosedConfig:
  """Constants of NAVSIM's metric-cache PDM-Closed (`MetricCacheProcessor.__init__`)."""

  speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
  fallback_target_velocity: float = 15.0
  min_gap_to_lead_agent: float = 1.0
  headway_time: float = 1.5
  accel_max: float = 1.5
  decel_max: float = 3.0
  acceleration_exponent: int = 10
  lateral_offsets: tuple[float, ...] = (-1.0, 1.0)
  proposal_poses: int = 40
  trajectory_poses: int = 50
  dt: float = 0.1
  leading_agent_update_rate: int = 2
  observation_sample_res: int = 2
  map_radius: float = 100.0
  max_vehicles: int = 50
  max_pedestrians: int = 25
  max_bicycles: int = 10
  max_static_objects: int = 50

  def __post_init__(self):
    if self.trajectory_poses < self.proposal_poses:
      raise ValueError(
        f"trajectory_poses ({self.trajectory_poses}) must be >= proposal_poses "
        f"({self.proposal_poses})"
      )
    if self.observation_sample_res < 1 or self.leading_agent_update_rate < 1:
      raise ValueError("observation_sample_res and leading_agent_update_rate must be >= 1")

  @property
  def observation_samples(self) -> int:
    """Forecast horizon in steps: the trajectory, or the proposals + 1 s for TTC if longer."""
    ttc = self.proposal_poses + int(1 / self.dt)
    return ttc if ttc > self.trajectory_poses else self.trajectory_poses


# ----------------------------------------------------------------------------------------------
# Paths


class Path:
  """A discrete path (`PDMPath`): linear interpolation of (x, y, unwrapped heading) by progress.

  Args:
    poses: (C, 2) or (C, 3) vertices; without headings, each vertex heads to the next (the last
      repeats), as nuPlan's baseline paths do.
  """

  def __init__(self, poses: np.ndarray):
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] not in (2, 3) or len(poses) < 2:
      raise ValueError(f"a path needs (C >= 2, 2 or 3) vertices, got shape {poses.shape}")
    if poses.shape[1] == 2:
      poses = with_vertex_headings(poses)
    self.discrete = poses
    self.states = poses.copy()
    self.states[:, 2] = np.unwrap(self.states[:, 2], axis=0)
    step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=-1)
    self.progress = np.cumsum(np.concatenate([[0.0], step]))
    self.linestring = shapely.linestrings(poses[:, :2])
    self._as_set = None

  @property
  def length(self) -> float:
    return float(self.progress[-1])

  def project(self, points) -> np.ndarray:
    """Progress of shapely points (or an array of them) along the path."""
    return shapely.line_locate_point(self.linestring, points)

  def interpolate(self, distances: np.ndarray) -> np.ndarray:
    """(..., 3) poses at the distances, clipped to [1e-5, length] (scipy's linear interp1d)."""
    if self._as_set is None:
      self._as_set = PathSet([self])
    d = np.asarray(distances, dtype=np.float64)
    flat = d.reshape(-1)
    out = self._as_set.interpolate(np.zeros(len(flat), dtype=np.int64), flat)
    return out.reshape(d.shape + (3,))

  def substring(self, start: float, end: float):
    """The vertices with progress in [start, end] as a LineString (shapely's substring if < 2)."""
    start = float(np.clip(start, 0.0, self.length))
    end = float(np.clip(end, 0.0, self.length))
    inside = (start <= self.progress) & (self.progress <= end)
    if inside.sum() > 1:
      return shapely.linestrings(self.states[inside, :2])
    return shapely.ops.substring(self.linestring, start, end)


class PathSet:
  """Several `Path`s interpolated in one call, each exactly as `Path.interpolate` does.

  The vertex search runs once over all paths: complex keys (path index + 1j * progress) sort
  lexicographically, so one `searchsorted` finds each distance's segment within its own path.
  """

  def __init__(self, paths: list[Path]):
    self.key = np.concatenate([i + 1j * p.progress for i, p in enumerate(paths)])
    self.progress = np.concatenate([p.progress for p in paths])
    self.states = np.concatenate([p.states for p in paths])
    sizes = np.array([len(p.progress) for p in paths])
    self.start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    self.stop = self.start + sizes
    self.length = np.array([p.length for p in paths])

  def interpolate(self, which: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(N, 3) poses of paths `which` (N,) at `distances` (N,), clipped to [1e-5, length].

    scipy's linear interp1d (`PDMPath.interpolate`): the segment is found with searchsorted
    (left), y = slope * (d - x_lo) + y_lo; headings are wrapped after, NaN set to 0.
    """
    d = np.clip(distances, 1e-5, self.length[which])
    hi = np.clip(
      np.searchsorted(self.key, which + 1j * d), self.start[which] + 1, self.stop[which] - 1
    )
    lo = hi - 1
    x_lo, x_hi = self.progress[lo], self.progress[hi]
    y_lo, y_hi = self.states[lo], self.states[hi]
    slope = (y_hi - y_lo) / (x_hi - x_lo)[:, None]
    out = slope * (d - x_lo)[:, None] + y_lo
    out[:, 2] = normalize_angle(out[:, 2])
    out[np.isnan(out)] = 0.0
    return out


def parallel_path(poses: np.ndarray, offset: float) -> np.ndarray:
  """Vertices moved by `offset` to the left of their heading (`parallel_discrete_path`)."""
  theta = poses[:, 2] + np.pi / 2
  return np.stack(
    [poses[:, 0] + np.cos(theta) * offset, poses[:, 1] + np.sin(theta) * offset, poses[:, 2]], -1
  )


# ----------------------------------------------------------------------------------------------
# Observation


@dataclasses.dataclass(frozen=True)
class ClosedLoopObservation:
  """PDM-Closed's constant-velocity forecast of the current frame (`PDMObservation.update`).

  Attributes:
    tokens: (N,) object tokens in NAVSIM's order: static objects, vehicles, pedestrians, bicycles
      (each nearest first), then red lights ("red_light_<connector id>").
    agent_index: (N,) index of the object in the cache's agents; -1 for red lights.
    polygons: (S, N) shapely polygons at forecast samples 0, res, 2 res, ... steps.
    centroids: (S, N) shapely centroids of `polygons`.
    trees: S STRtrees over `polygons` (node capacity 10, as `PDMOccupancyMap`).
    dxy: (N, 2) forecast velocity (zero for static objects and red lights).
    speed: (N,) speed of agents, 0 for the others; heading: (N,) box headings.
    is_red_light: (N,) bool; collided: (N,) bool, overlapped by the ego at t = 0.
    sample_res: steps per forecast sample.
  """

  tokens: np.ndarray
  agent_index: np.ndarray
  polygons: np.ndarray
  centroids: np.ndarray
  trees: list
  dxy: np.ndarray
  speed: np.ndarray
  heading: np.ndarray
  is_red_light: np.ndarray
  collided: np.ndarray
  sample_res: int

  def sample(self, time_idx: int) -> int:
    """Forecast sample of a 0.1 s step."""
    return time_idx // self.sample_res


def ego_footprints(poses: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
  """(...,) shapely ego boxes of rear-axle poses (..., 3) (`CarFootprint.build_from_rear_axle`)."""
  c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
  # Corners front-left, rear-left, rear-right, front-right around the box centre.
  lon = vehicle.rear_axle_to_center + np.array([1.0, -1.0, -1.0, 1.0]) * (vehicle.length / 2)
  lat = np.array([1.0, 1.0, -1.0, -1.0]) * (vehicle.width / 2)
  x = poses[..., 0, None] + lon * c[..., None] - lat * s[..., None]
  y = poses[..., 1, None] + lon * s[..., None] + lat * c[..., None]
  return shapely.polygons(np.stack([x, y], -1))


def _nearest(candidates: np.ndarray, dist: np.ndarray, limit: int) -> np.ndarray:
  order = np.argsort(dist[candidates])
  return candidates[order][:limit]


def closed_loop_observation(
  ego_state: np.ndarray,
  boxes: np.ndarray,
  velocity: np.ndarray,
  classes: np.ndarray,
  present: np.ndarray,
  red_lights: list,
  *,
  config: PDMClosedConfig = PDMClosedConfig(),
  vehicle: VehicleParameters = PACIFICA,
) -> ClosedLoopObservation:
  """Builds PDM-Closed's observation from the current frame.

  Args:
    ego_state: (11,) initial ego state (rear axle).
    boxes: (A, 5) current boxes (x, y, heading, length, width); velocity: (A, 2) global.
    classes: (A,) indices into `metric_cache.OBJECT_CLASSES`.
    present: (A,) objects of the current frame.
    red_lights: (connector id, shapely polygon) of the red on-route lane connectors now.
    config: PDM-Closed constants.

  Returns:
    The observation.
  """
  ego_poly = ego_footprints(ego_state[:3], vehicle)
  centre = along_heading(ego_state[:3], vehicle.rear_axle_to_center)
  dist = np.hypot(boxes[:, 0] - centre[0], boxes[:, 1] - centre[1])
  cls = np.asarray(classes)
  ok = np.asarray(present, dtype=bool) & (dist <= config.map_radius)
  ok &= cls != OBJECT_CLASSES.index("ego")
  dynamic = {
    OBJECT_CLASSES.index("vehicle"): config.max_vehicles,
    OBJECT_CLASSES.index("pedestrian"): config.max_pedestrians,
    OBJECT_CLASSES.index("bicycle"): config.max_bicycles,
  }
  static = _nearest(
    np.flatnonzero(ok & ~np.isin(cls, list(dynamic))), dist, config.max_static_objects
  )
  moving = [_nearest(np.flatnonzero(ok & (cls == c)), dist, n) for c, n in dynamic.items()]
  order = np.concatenate([static] + moving).astype(np.int64)
  num_static = len(static)

  b = boxes[order]
  corners = box_corners(*b.T)  # (n, 4, 2)
  v = velocity[order]
  speed = np.hypot(v[:, 0], v[:, 1])
  forward = np.abs(normalize_angle(b[:, 2] - np.arctan2(v[:, 1], v[:, 0]))) < np.pi / 2
  track_heading = np.where(forward, b[:, 2], normalize_angle(b[:, 2] + np.pi))
  dxy = np.stack([np.cos(track_heading) * speed, np.sin(track_heading) * speed], -1)
  dxy[:num_static] = 0.0
  speed[:num_static] = 0.0

  red_ids = [str(i) for i, _ in red_lights]
  red_polys = np.array([p for _, p in red_lights], dtype=object).reshape(-1)
  samples = np.arange(
    0, config.observation_samples + config.observation_sample_res, config.observation_sample_res
  )
  polygons = np.empty((len(samples), len(order) + len(red_ids)), dtype=object)
  for i, sample in enumerate(samples):
    delta_t = float(sample) * config.dt
    polygons[i, : len(order)] = shapely.polygons(corners + delta_t * dxy[:, None])
    polygons[i, len(order) :] = red_polys
  trees = [shapely.STRtree(row, node_capacity=10) for row in polygons]
  # GEOS centroids: the boxes' in numpy (the same bits), the red lights' from GEOS.
  xy = np.empty(polygons.shape + (2,))
  xy[:, : len(order)] = geometry.quad_centroids(
    corners[None] + samples[:, None, None, None] * config.dt * dxy[None, :, None]
  )
  if red_ids:
    xy[:, len(order) :] = shapely.get_coordinates(shapely.centroid(red_polys))[None]
  centroids = shapely.points(xy)

  n = polygons.shape[1]
  is_red = np.zeros(n, dtype=bool)
  is_red[len(order) :] = True
  hit = np.zeros(n, dtype=bool)
  hit[trees[0].query(ego_poly, predicate="intersects")] = True
  if is_red.any():
    hit[is_red] &= shapely.within(ego_poly, polygons[0, is_red])
  return ClosedLoopObservation(
    tokens=np.array([str(i) for i in order] + [f"red_light_{i}" for i in red_ids], dtype=object),
    agent_index=np.concatenate([order, np.full(len(red_ids), -1, dtype=np.int64)]),
    polygons=polygons,
    centroids=centroids,
    trees=trees,
    dxy=np.concatenate([dxy, np.zeros((len(red_ids), 2))]),
    speed=np.concatenate([speed, np.zeros(len(red_ids))]),
    heading=np.concatenate([b[:, 2], np.zeros(len(red_ids))]),
    is_red_light=is_red,
    collided=hit,
    sample_res=config.observation_sample_res,
  )


# ----------------------------------------------------------------------------------------------
# Proposals


# The lead search's shorter paths (`PDMClosedGenerator._init_prefixes`): cut this far (m) past
# the corridor, the rest boxed in chunks of this many segments; margin (m) of the distance bound.
_PREFIX_CUT = 30.0
_PREFIX_CHUNK = 16
_PREFIX_BOUND_MARGIN = 1e-3


class PDMClosedGenerator:
  """Unrolls PDM-Closed's IDM proposals (`PDMGenerator`), then extends the selected one.

  Args:
    centerline: (C, 3) (or (C, 2)) route centerline vertices.
    ego_state: (11,) initial ego state (rear axle; velocity in the ego frame).
    observation: `closed_loop_observation` of the same frame.
    speed_limit: speed limit of the starting lane in m/s, or None.
    config: PDM-Closed constants.
  """

  def __init__(
    self,
    centerline: np.ndarray,
    ego_state: np.ndarray,
    observation: ClosedLoopObservation,
    *,
    speed_limit: float | None = None,
    config: PDMClosedConfig = PDMClosedConfig(),
    vehicle: VehicleParameters = PACIFICA,
  ):
    self.config = config
    self.vehicle = vehicle
    self.obs = observation
    base = Path(centerline)
    self.paths = [base] + [Path(parallel_path(base.discrete, o)) for o in config.lateral_offsets]
    fractions = np.asarray(config.speed_limit_fractions, dtype=np.float64)
    limit = config.fallback_target_velocity if speed_limit is None else float(speed_limit)
    self.targets = np.tile(fractions * limit, len(self.paths))
    n = len(fractions)
    self.path_of = np.repeat(np.arange(len(self.paths)), n)
    p, t = len(self.targets), config.trajectory_poses + 1
    self.progress = np.zeros((p, t))
    self.velocity = np.zeros((p, t))
    self.lead = np.zeros((p, t, 3))  # progress, velocity, rear length
    self.poses = np.zeros((p, t, 3))
    rear_axle = shapely.points(ego_state[:2])
    for i, path in enumerate(self.paths):
      rows = self.path_of == i
      s0 = float(path.project(rear_axle))
      self.progress[rows, 0] = s0
      self.poses[rows, 0] = path.interpolate(np.array([s0]))[0]
    self.velocity[:, 0] = ego_state[3]
    horizon = abs(float(self.targets[:n].max())) * config.trajectory_poses * config.dt
    corridors = []
    for i, path in enumerate(self.paths):
      s0 = self.progress[self.path_of == i, 0][0]
      ahead = path.substring(s0, s0 + horizon)
      corridors.append(shapely.buffer(ahead, vehicle.width / 2, cap_style="square"))
    self.corridors = np.array(corridors, dtype=object)
    self.linestrings = np.array([path.linestring for path in self.paths], dtype=object)
    self.path_set = PathSet(self.paths)
    self._approach = 2 * np.sqrt(config.accel_max * config.decel_max)
    self._unrolled = False
    self._row_plans = {}
    self._init_prefixes(horizon)

  def _init_prefixes(self, horizon: float) -> None:
    """Shorter paths for the centroid projections of the lead search (`_locate`).

    GEOS projects a point on the first segment at the smallest distance and measures the length
    before it in segment order, so a path cut after that segment gives the same progress bit for
    bit. A candidate object meets the corridor: its centroid is within its reach (farthest
    vertex) plus the corridor's half diagonal of the corridor's path piece, so the nearest
    segment lies before the cut whenever the rest of the path, boxed in chunks, is farther.
    """
    obs = self.obs
    cents = obs.centroids  # (S, N)
    self._centroid_xy = shapely.get_coordinates(cents.reshape(-1)).reshape(cents.shape + (2,))
    n_obj = cents.shape[1]
    reach = np.zeros(n_obj)
    if n_obj:
      xy, owner = shapely.get_coordinates(obs.polygons[0], return_index=True)
      np.maximum.at(reach, owner, np.hypot(*(xy - self._centroid_xy[0, owner]).T))
    # Margin of the bound: far above the rounding of GEOS's distances and of the forecast's
    # translated centroids (the reach is measured at sample 0).
    self._reach = reach + self.vehicle.width / 2 * np.sqrt(2.0) + _PREFIX_BOUND_MARGIN
    # Per path: the cut path and the boxes (lo, hi) of the rest's chunks, padded with empty
    # boxes (lo inf, hi -inf: infinitely far); paths too short to cut keep only empty boxes.
    self._cut_lines = np.array([path.linestring for path in self.paths], dtype=object)
    boxes = []
    for i, path in enumerate(self.paths):
      s0 = self.progress[self.path_of == i, 0][0]
      cut = int(np.searchsorted(path.progress, s0 + horizon + _PREFIX_CUT, side="right"))
      if cut >= len(path.progress) - 1:
        boxes.append(None)
        continue
      xy = path.discrete[cut:, :2]
      starts = np.arange(0, len(xy) - 1, _PREFIX_CHUNK)
      # Chunk c spans vertices starts[c] .. starts[c + 1] (the next chunk's first included).
      lo = np.minimum.reduceat(xy[:-1], starts)
      hi = np.maximum.reduceat(xy[:-1], starts)
      ends = xy[np.minimum(starts + _PREFIX_CHUNK, len(xy) - 1)]
      boxes.append((np.minimum(lo, ends), np.maximum(hi, ends)))
      self._cut_lines[i] = shapely.linestrings(path.discrete[: cut + 1, :2])
    m = max([len(b[0]) for b in boxes if b is not None], default=1)
    self._rest_lo = np.full((len(self.paths), m, 2), np.inf)
    self._rest_hi = np.full((len(self.paths), m, 2), -np.inf)
    for i, b in enumerate(boxes):
      if b is not None:
        self._rest_lo[i, : len(b[0])], self._rest_hi[i, : len(b[1])] = b

  def _locate(self, k: int, owner: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Progress of the centroids of objects `cand` at sample k along paths `owner` (GEOS)."""
    p = self._centroid_xy[k, cand][:, None]  # (n, 1, 2)
    # Distance of each centroid to each box of its path's cut-off rest (0 inside a box).
    gap = np.maximum(np.maximum(self._rest_lo[owner] - p, p - self._rest_hi[owner]), 0.0)
    far = np.hypot(gap[..., 0], gap[..., 1]).min(axis=-1) > self._reach[cand]
    lines = np.where(far, self._cut_lines[owner], self.linestrings[owner])
    return shapely.line_locate_point(lines, self.obs.centroids[k, cand])

  def proposals(self) -> np.ndarray:
    """(P, proposal_poses + 1, 3) proposal poses (global rear axle, 0.1 s)."""
    rows = slice(None)
    end = self.config.proposal_poses + 1
    for t in range(1, end):
      self._step(rows, t)
    self._set_poses(rows, slice(1, end))
    self._unrolled = True
    return self.poses[:, :end].copy()

  def trajectory(self, best: int) -> np.ndarray:
    """(trajectory_poses + 1, 3) poses of proposal `best`, unrolled to the trajectory horizon."""
    if not self._unrolled:
      raise RuntimeError("PDMClosedGenerator.trajectory: call proposals() first")
    rows = slice(best, best + 1)
    start, end = self.config.proposal_poses + 1, self.config.trajectory_poses + 1
    for t in range(start, end):
      self._step(rows, t)
    self._set_poses(rows, slice(start, end))
    return self.poses[best].copy()

  def _step(self, rows: slice, t: int) -> None:
    if t % self.config.leading_agent_update_rate:
      self.lead[rows, t] = self.lead[rows, t - 1]
    else:
      self._set_poses(rows, slice(t - 1, t))
      self._update_leads(rows, t)
    self._propagate(rows, t)

  def _set_poses(self, rows: slice, steps: slice) -> None:
    """Poses of `rows` at `steps` from their progress (poses are only read where needed)."""
    progress = self.progress[rows, steps]
    which = np.broadcast_to(self.path_of[rows, None], progress.shape)
    poses = self.path_set.interpolate(which.reshape(-1), progress.reshape(-1))
    self.poses[rows, steps] = poses.reshape(progress.shape + (3,))

  def _update_leads(self, rows: slice, t: int) -> None:
    """Leading objects of step t for `rows` (`PDMGenerator._update_leading_agents`)."""
    obs = self.obs
    k = obs.sample(t)
    key = (rows.start, rows.stop)
    if key not in self._row_plans:
      path_of = self.path_of[rows]
      used = np.unique(path_of)
      # The first row of each row's path and the row order, for the forward fill below.
      self._row_plans[key] = (
        path_of,
        used,
        np.searchsorted(path_of, path_of),
        np.arange(len(path_of)),
      )
    path_of, used, first, order = self._row_plans[key]
    n = len(path_of)
    hits = obs.trees[k].query(self.corridors[used], predicate="intersects")
    keep = ~obs.collided[hits[1]]
    # Candidate pairs (path, object) in the occupancy map's query order: ties go to the first.
    owner, cand = used[hits[0][keep]], hits[1][keep]
    current = self.progress[rows, t - 1]
    has = sets_speed = np.zeros(n, dtype=bool)
    gap = speed = np.zeros(n)
    if len(cand):
      progress = self._locate(k, owner, cand)
      ahead = (path_of[:, None] == owner[None]) & (progress[None] > current[:, None])
      row, pair = np.nonzero(ahead)
      if len(row):
        # Polygon distances only where a proposal can take the object as its lead.
        starts = np.empty(len(row), dtype=bool)  # rows come sorted from np.nonzero
        starts[0] = True
        np.not_equal(row[1:], row[:-1], out=starts[1:])
        need, slot = row[starts], np.cumsum(starts) - 1
        feet = ego_footprints(self.poses[rows, t - 1][need], self.vehicle)
        masked = np.full(ahead.shape, np.inf)
        masked[row, pair] = shapely.distance(feet[slot], obs.polygons[k, cand[pair]])
        nearest = np.argmin(masked, axis=1)
        has = ahead.any(axis=1)
        gap = masked[np.arange(n), nearest]
        obj = cand[nearest]
        heading = self.poses[rows, t - 1, 2]
        speed = np.cos(normalize_angle(obs.heading[obj] - heading)) * obs.speed[obj]
        sets_speed = has & ~obs.is_red_light[obj]
    # NAVSIM fills one record per path, proposal after proposal: a field a proposal does not set
    # keeps the previous proposal's value (0 for the first). Forward fill within each path.
    last_speed = np.maximum.accumulate(np.where(sets_speed, order, -1))
    last_free = np.maximum.accumulate(np.where(~has, order, -1))
    lead = self.lead[rows, t]
    lead[:, 0] = np.where(has, current + gap, self.path_set.length[path_of])
    lead[:, 1] = np.where(last_speed >= first, speed[np.maximum(last_speed, 0)], 0.0)
    lead[:, 2] = np.where(last_free >= first, self.vehicle.length / 2, 0.0)

  def _propagate(self, rows: slice, t: int) -> None:
    """One explicit-Euler IDM step (`BatchIDMPolicy.propagate`)."""
    c = self.config
    x, v = self.progress[rows, t - 1], self.velocity[rows, t - 1]
    lead = self.lead[rows, t]
    s_star = c.min_gap_to_lead_agent + v * c.headway_time + (v * (v - lead[:, 1])) / self._approach
    s_alpha = np.maximum(lead[:, 0] - x - lead[:, 2], c.min_gap_to_lead_agent)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
      v_dot = c.accel_max * (
        1 - (v / self.targets[rows]) ** c.acceleration_exponent - (s_star / s_alpha) ** 2
      )
    self.progress[rows, t] = x + c.dt * v
    self.velocity[rows, t] = v + c.dt * np.clip(v_dot, -c.decel_max, c.accel_max)
