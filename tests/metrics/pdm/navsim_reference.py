"""A plain, per-proposal reference of NAVSIM's PDM scorer, for cross-checking our vector scorer.

It follows the structure of NAVSIM's own code (`PDMSimulator`, `BatchLQRTracker`,
`BatchKinematicBicycleModel`, `PDMScorer`, `pdm_comfort_metrics`, `pdm_score`): Python loops over
proposals and time steps, shapely polygons, STRtree queries with the same predicates. It reads
only the metric cache's arrays and turns them into shapely geometry itself, so it shares no code
with `drivefuture_jax.metrics.pdm` beyond the cache's data layout. Its angle wrapping, frame
changes and box corners are written out too, deliberately independent of `drivefuture_jax.geometry`.

Versions: "v1" is NAVSIM v1.1 (PDMS), "v2" the current EPDMS scorer. Shapes: P proposals, 8 poses
at 0.5 s, 41 simulated states at 0.1 s with 11 channels (x, y, heading, vx, vy, ax, ay, steering
angle, steering rate, yaw rate, yaw acceleration).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from scipy.signal import savgol_filter
from shapely.geometry import LineString, Point, Polygon
from shapely.strtree import STRtree

# nuPlan `get_pacifica_parameters()`.
HALF_WIDTH = 1.1485
FRONT_LENGTH = 4.049
REAR_LENGTH = 1.127
WHEEL_BASE = 3.089
HALF_LENGTH = (FRONT_LENGTH + REAR_LENGTH) / 2.0
REAR_AXLE_TO_CENTER = FRONT_LENGTH - HALF_LENGTH

DT = 0.1
NUM_POSES = 40

# BatchLQRTracker defaults.
Q_LON, R_LON = 10.0, 1.0
Q_LAT = np.diag([1.0, 10.0, 0.0])
R_LAT = 1.0
TRACKING_HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2

# BatchKinematicBicycleModel defaults.
MAX_STEERING = np.pi / 3.0
ACCEL_TAU = 0.2
STEER_TAU = 0.05

# nuPlan collision classification and IDM angle helpers.
COLLISION_STOPPED_SPEED = 5e-2
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0

# Comfort bounds (pdm_comfort_metrics.py).
LON_ACCEL = (-4.05, 2.40)
MAX_LAT_ACCEL = 4.89
MAX_JERK = 8.37
MAX_LON_JERK = 4.13
MAX_YAW_ACCEL = 1.93
MAX_YAW_RATE = 0.95
EC_THRESHOLDS = dict(acceleration=0.7, jerk=0.5, yaw_rate=0.1, yaw_accel=0.1)

AGENT_CLASS_COUNT = 4  # vehicle, pedestrian, bicycle, ego: nuPlan AGENT_TYPES
RED_LIGHT = "red_light"

# Drivable-map layers. NAVSIM's `PDMDrivableMap.from_simulation` stores ROADBLOCK, lanes and lane
# connectors (interior edges of roadblocks and roadblock connectors), INTERSECTION and
# CARPARK_AREA; the roadblock-connector polygons themselves are not in the map.
DRIVABLE_LAYERS = ("roadblock", "intersection", "drivable_area", "carpark")


# Deliberately independent of drivefuture_jax.geometry (see the module docstring).
def normalize_angle(a):
  return np.arctan2(np.sin(a), np.cos(a))


# ----------------------------------------------------------------------------------------------
# Trajectory interpolation (pdm_score.transform_trajectory + get_trajectory_as_array)


def _sample_times(start_us: int, last_us: int) -> list[int]:
  """`get_trajectory_as_array`'s 41 microsecond times: float seconds since the epoch, truncated."""
  start_s = start_us * 1e-6
  out = []
  for t in np.arange(0.0, NUM_POSES * DT + DT, DT):
    out.append(min(max(int((t + start_s) * 1e6), start_us), last_us))
  return out


def _interp_states(key_us, key_xy, key_h, times) -> np.ndarray:
  """(len(times), 11) states interpolated like nuPlan's InterpolatedTrajectory."""
  from scipy.interpolate import interp1d

  key_us = np.asarray(key_us, dtype=np.float64)
  fx = interp1d(key_us, np.asarray(key_xy), axis=0)
  fh = interp1d(key_us, np.unwrap(np.asarray(key_h)), axis=0)
  out = np.zeros((len(times), 11))
  for i, t in enumerate(times):
    out[i, :2] = fx(float(t))
    out[i, 2] = normalize_angle(fh(float(t)))
  return out


def proposal_states(ego_state: np.ndarray, local_poses: np.ndarray, start_us: int = 0):
  """(41, 11) states of the agent's 8 local poses, sampled every 0.1 s like NAVSIM.

  The poses become global (`relative_to_absolute_poses`), are prefixed by the initial ego state
  and stamped with `_get_fixed_timesteps`' times, then interpolated linearly in time (headings
  through an unwrapped angle interpolator) at `get_trajectory_as_array`'s times; only the poses
  feed the LQR tracker.
  """
  x0, y0, h0 = ego_state[:3]
  c, s = np.cos(h0), np.sin(h0)
  key_xy = [(x0, y0)]
  key_h = [h0]
  for px, py, ph in local_poses:
    key_xy.append((x0 + c * px - s * py, y0 + s * px + c * py))
    key_h.append(normalize_angle(h0 + ph))
  key_us = [start_us] + [
    int(t * 1e6) for t in (np.arange(0.0, 4.0, 0.5) + 0.5 + start_us * 1e-6).tolist()
  ]
  return _interp_states(key_us, key_xy, key_h, _sample_times(start_us, key_us[-1]))


def reference_states(pdm_closed_poses: np.ndarray, start_us: int = 0) -> np.ndarray:
  """(41, 11) states of the PDM-Closed trajectory (poses every 0.1 s from start_us)."""
  p = np.asarray(pdm_closed_poses)
  key_us = [start_us + k * 100000 for k in range(len(p))]
  return _interp_states(key_us, p[:, :2], p[:, 2], _sample_times(start_us, key_us[-1]))


# ----------------------------------------------------------------------------------------------
# LQR tracker (batch_lqr.py, batch_lqr_utils.py), one proposal at a time


def _integrate(initial: float, derivatives: np.ndarray) -> np.ndarray:
  return initial + np.concatenate([[0.0], np.cumsum(derivatives * DT)])


def fit_profiles(poses: np.ndarray):
  """Velocity and curvature profiles of one pose sequence (N, 3) -> (N-1,), (N-1,)."""
  d = np.diff(poses, axis=0)
  xy = d[:, :2]
  dh = normalize_angle(d[:, 2])
  m = len(xy)
  heading = poses[:-1, 2]
  # Displacement k = dt * (v0 + dt * sum_{j<k} a_j) along the heading of pose k.
  a = np.zeros((2 * m, m))
  for k in range(m):
    direction = (np.cos(heading[k]), np.sin(heading[k]))
    for r, comp in enumerate(direction):
      a[2 * k + r, 0] = comp * DT
      for j in range(1, k + 1):
        a[2 * k + r, j] = comp * DT**2
  y = xy.reshape(-1)
  # "Jerk" penalty as NAVSIM's _make_banded_difference_matrix leaves it: its [:, :-1] = -I
  # assignment overwrites the +1 band, so row i penalises -a_{i+1}, and the last row also +a_{m-1}.
  rj = np.zeros((m - 2, m))
  for i in range(m - 2):
    rj[i, i + 1] = -1.0
  rj[m - 3, m - 1] = 1.0
  sol = np.linalg.pinv(a.T @ a + JERK_PENALTY * rj.T @ rj) @ a.T @ y
  velocity = _integrate(sol[0], sol[1:])
  # Heading change k = dt * v_k * (kappa0 + dt * sum_{j<k} kappa_rate_j).
  b = np.zeros((m, m))
  for k in range(m):
    b[k, 0] = velocity[k] * DT
    for j in range(1, k + 1):
      b[k, j] = velocity[k] * DT**2
  q = CURVATURE_RATE_PENALTY * np.eye(m)
  q[0, 0] = INITIAL_CURVATURE_PENALTY
  sol_k = np.linalg.pinv(b.T @ b + q) @ b.T @ dh
  curvature = _integrate(sol_k[0], sol_k[1:])
  return velocity, curvature


def lqr_command(state, step, poses, velocity_profile, curvature_profile):
  """(acceleration, steering rate) command of the tracker at iteration `step`."""
  ref = poses[step]
  ex, ey = state[0] - ref[0], state[1] - ref[1]
  lat_err = -ex * np.sin(ref[2]) + ey * np.cos(ref[2])
  head_err = normalize_angle(state[2] - ref[2])
  v0 = state[3]
  n = len(velocity_profile)
  ref_idx = min(step + TRACKING_HORIZON, n - 1)
  v_ref = velocity_profile[ref_idx]
  kappa = np.empty(TRACKING_HORIZON)
  length = ref_idx - step
  kappa[:length] = curvature_profile[step:ref_idx]
  kappa[length:] = curvature_profile[ref_idx]

  if v_ref <= STOPPING_VELOCITY and v0 <= STOPPING_VELOCITY:
    return -STOPPING_GAIN * (v0 - v_ref), 0.0

  # Longitudinal: one step of v_N = v_0 + N dt a.
  b_lon = TRACKING_HORIZON * DT
  accel = -(b_lon * Q_LON * (v0 - v_ref)) / (b_lon * Q_LON * b_lon + R_LON)

  # Lateral: chain the linearised dynamics over the horizon with the planned speeds.
  speeds = v0 + np.arange(TRACKING_HORIZON) * accel * DT
  a_mat = np.eye(3)
  b_vec = np.zeros(3)
  g_vec = np.zeros(3)
  for k in range(TRACKING_HORIZON):
    step_mat = np.eye(3)
    step_mat[0, 1] = speeds[k] * DT
    step_mat[1, 2] = speeds[k] * DT / WHEEL_BASE
    affine = np.array([0.0, -speeds[k] * kappa[k] * DT, 0.0])
    a_mat = step_mat @ a_mat
    b_vec = step_mat @ b_vec + np.array([0.0, 0.0, DT])
    g_vec = step_mat @ g_vec + affine
  err = a_mat @ np.array([lat_err, head_err, state[7]]) + g_vec
  err[1:] = np.arctan2(np.sin(err[1:]), np.cos(err[1:]))
  steer_rate = -(b_vec @ Q_LAT @ err) / (b_vec @ Q_LAT @ b_vec + R_LAT)
  return accel, steer_rate


def bicycle_step(state, accel_cmd, steer_rate_cmd):
  """One 0.1 s step of the kinematic bicycle with first-order command lags."""
  accel = state[5]
  steer = state[7]
  ideal_steer = DT * steer_rate_cmd + steer
  new_accel = DT / (DT + ACCEL_TAU) * (accel_cmd - accel) + accel
  new_steer = DT / (DT + STEER_TAU) * (ideal_steer - steer) + steer
  new_steer_rate = (new_steer - steer) / DT
  # The derivatives use the propagating state: new acceleration and steering rate, but the
  # speed, heading and steering angle of the previous step.
  v = state[3]
  out = state.copy()
  out[0] = state[0] + v * np.cos(state[2]) * DT
  out[1] = state[1] + v * np.sin(state[2]) * DT
  out[2] = normalize_angle(state[2] + v * np.tan(steer) / WHEEL_BASE * DT)
  out[3] = v + new_accel * DT
  out[4] = 0.0
  out[7] = np.clip(steer + new_steer_rate * DT, -MAX_STEERING, MAX_STEERING)
  out[9] = out[3] * np.tan(out[7]) / WHEEL_BASE
  out[5] = new_accel
  out[6] = 0.0
  out[10] = (out[9] - state[9]) / DT
  out[8] = new_steer_rate
  return out


def simulate(states: np.ndarray, ego_state: np.ndarray) -> np.ndarray:
  """(41, 11) closed-loop states tracking one proposal's (41, 11) reference states."""
  poses = states[:, :3]
  velocity, curvature = fit_profiles(poses)
  out = np.zeros((NUM_POSES + 1, 11))
  out[0] = ego_state
  for t in range(1, NUM_POSES + 1):
    a_cmd, s_cmd = lqr_command(out[t - 1], t - 1, poses, velocity, curvature)
    out[t] = bicycle_step(out[t - 1], a_cmd, s_cmd)
  return out


# ----------------------------------------------------------------------------------------------
# Scene geometry from the cache arrays


def _rings(edges: np.ndarray) -> list[list[tuple]]:
  """Closed rings of one polygon's padded edge list (consecutive edges share end points)."""
  rings, ring = [], []
  for x0, y0, x1, y1 in edges:
    if not np.isfinite(x0):
      continue
    if ring and (x0, y0) != ring[-1]:
      rings.append(ring)
      ring = []
    if not ring:
      ring.append((x0, y0))
    ring.append((x1, y1))
  if ring:
    rings.append(ring)
  return rings


def polygon_from_edges(edges: np.ndarray) -> Polygon:
  rings = _rings(edges)
  return Polygon(rings[0], rings[1:])


def box_polygon(x, y, heading, length, width) -> Polygon:
  c, s = np.cos(heading), np.sin(heading)
  pts = []
  for lon, lat in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
    dx, dy = lon * length / 2, lat * width / 2
    pts.append((x + c * dx - s * dy, y + s * dx + c * dy))
  return Polygon(pts)


@dataclasses.dataclass
class TrackedObject:
  token: str
  is_agent: bool  # nuPlan `Agent` (else `StaticObject`)
  class_index: int
  speed: float  # speed of the object as first seen in the observation


@dataclasses.dataclass
class OccupancyMap:
  tokens: list
  polygons: list
  tree: STRtree


class Scene:
  """Shapely view of one metric cache: observation, drivable map, centerline."""

  def __init__(self, cache):
    self.version = cache.version
    self.timestamp_us = int(cache.timestamp_us)
    self.ego_state = np.asarray(cache.ego_state, dtype=np.float64)
    self.pdm_closed_poses = np.asarray(cache.pdm_closed_poses)
    self.human_future = np.asarray(cache.human_future)
    self.human_past = np.asarray(cache.human_past_states)
    self.scene_type = cache.scene_type
    self.centerline = LineString(np.asarray(cache.centerline))

    # Drivable map: lanes (LANE / LANE_CONNECTOR), then the drivable-area layers.
    self.map_polygons, self.map_types, self.map_tokens = [], [], []
    for i in range(cache.lanes.num_polygons):
      self.map_polygons.append(polygon_from_edges(cache.lanes.edges[i]))
      self.map_types.append("lane")
      self.map_tokens.append(str(cache.lane_ids[i]))
    kinds = ("roadblock", "roadblock_connector", "intersection", "carpark", "drivable_area")
    for i in range(cache.drivable.num_polygons):
      kind = kinds[int(cache.drivable_kind[i])]
      if kind == "roadblock_connector":
        continue
      self.map_polygons.append(polygon_from_edges(cache.drivable.edges[i]))
      self.map_types.append(kind)
      self.map_tokens.append(f"{kind}_{i}")
    self.map_tree = STRtree(self.map_polygons)
    self.lane_idx = [i for i, k in enumerate(self.map_types) if k == "lane"]
    route = {str(cache.lane_ids[i]) for i in np.flatnonzero(cache.lane_on_route)}
    self.route_idx = [i for i in self.lane_idx if self.map_tokens[i] in route]
    self.drivable_idx = [i for i, k in enumerate(self.map_types) if k in DRIVABLE_LAYERS]

    # Observation: one occupancy map per 0.1 s step; red lights only in v2.
    boxes, valid = np.asarray(cache.agent_boxes), np.asarray(cache.agent_valid)
    vel = np.asarray(cache.agent_velocity)
    ids = [str(t) for t in cache.agent_track_ids]
    self.objects: dict[str, TrackedObject] = {}
    self.observation: list[OccupancyMap] = []
    red = [polygon_from_edges(e) for e in cache.red_light_edges]
    for t in range(boxes.shape[0]):
      tokens, polys = [], []
      for a in range(boxes.shape[1]):
        if not valid[t, a]:
          continue
        tok = ids[a]
        tokens.append(tok)
        polys.append(box_polygon(*boxes[t, a]))
        if tok not in self.objects:
          cls = int(cache.agent_class[a])
          self.objects[tok] = TrackedObject(
            tok, cls < AGENT_CLASS_COUNT, cls, float(np.hypot(*vel[t, a]))
          )
      if self.version == "v2":
        for r, rid in enumerate(cache.red_light_ids):
          if cache.red_light_active[t, r]:
            tokens.append(f"{RED_LIGHT}_{rid}")
            polys.append(red[r])
      self.observation.append(OccupancyMap(tokens, polys, STRtree(polys)))

  def in_layer(self, point, layer: str) -> bool:
    """`PDMDrivableMap.is_in_layer`: the point lies strictly within a polygon of the layer."""
    hits = self.map_tree.query(Point(point), predicate="within")
    return any(self.map_types[i] == layer for i in hits)


# ----------------------------------------------------------------------------------------------
# PDMScorer, one proposal at a time


def ego_coords(states: np.ndarray) -> np.ndarray:
  """(T, 5, 2) front-left, rear-left, rear-right, front-right corners and centre."""
  out = np.zeros((len(states), 5, 2))
  for t, s in enumerate(states):
    c, sn = np.cos(s[2]), np.sin(s[2])
    cx, cy = s[0] + REAR_AXLE_TO_CENTER * c, s[1] + REAR_AXLE_TO_CENTER * sn
    for k, (lon, lat) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
      dx, dy = lon * HALF_LENGTH, lat * HALF_WIDTH
      out[t, k] = (cx + c * dx - sn * dy, cy + sn * dx + c * dy)
    out[t, 4] = (cx, cy)
  return out


def relative_angle(ego_pose, agent_xy) -> float:
  """nuPlan `get_agent_relative_angle`: angle between ego heading and the direction to agent."""
  v = np.asarray(agent_xy) - np.asarray(ego_pose[:2])
  ego_vec = np.array([np.cos(ego_pose[2]), np.sin(ego_pose[2])])
  return float(np.arccos(np.dot(ego_vec, v / np.linalg.norm(v))))


def is_agent_ahead(ego_pose, agent_xy) -> bool:
  return relative_angle(ego_pose, agent_xy) < np.deg2rad(AHEAD_DEG)


def is_agent_behind(ego_pose, agent_xy) -> bool:
  return relative_angle(ego_pose, agent_xy) > np.deg2rad(BEHIND_DEG)


def collision_type(state, ego_poly: Polygon, obj: TrackedObject, obj_poly: Polygon) -> str:
  """pdm_scorer_utils.get_collision_type."""
  if np.hypot(state[3], state[4]) <= COLLISION_STOPPED_SPEED:
    return "stopped_ego"
  if (not obj.is_agent) or obj.speed <= COLLISION_STOPPED_SPEED:
    return "stopped_track"
  centroid = obj_poly.centroid
  if is_agent_behind(state[:3], (centroid.x, centroid.y)):
    return "active_rear"
  coords = list(ego_poly.exterior.coords)
  if LineString([coords[0], coords[3]]).intersects(obj_poly):
    return "active_front"
  return "active_lateral"


def ego_areas(scene: Scene, coords: np.ndarray) -> np.ndarray:
  """(T, 3) multiple_lanes, non_drivable_area, oncoming_traffic flags."""
  out = np.zeros((len(coords), 3), dtype=bool)
  # `contains_xy` is `poly.contains(Point(p))` for many points at once.
  xs, ys = coords[..., 0].reshape(-1), coords[..., 1].reshape(-1)
  contained = np.array([shapely.contains_xy(poly, xs, ys) for poly in scene.map_polygons])
  contained = contained.reshape(len(scene.map_polygons), len(coords), 5)
  for t in range(len(coords)):
    inside = contained[:, t]
    corners, centre = inside[:, :4], inside[:, 4]
    lane_counts = corners[scene.lane_idx].sum(-1)
    out[t, 0] = (lane_counts > 0).sum() > 1 and np.all(lane_counts != 4)
    out[t, 1] = corners[scene.drivable_idx].any(0).sum() < 4
    out[t, 2] = centre[scene.route_idx].sum() == 0
  return out


def no_at_fault_collision(scene, states, polys, areas) -> float:
  score = 1.0
  ignored: list[str] = []
  for t in range(NUM_POSES + 1):
    occ = scene.observation[t]
    for g in occ.tree.query(polys[t], predicate="intersects"):
      token = occ.tokens[g]
      if RED_LIGHT in token or token in ignored:
        continue
      obj = scene.objects[token]
      kind = collision_type(states[t], polys[t], obj, occ.polygons[g])
      lateral_fault = (areas[t, 0] or areas[t, 1]) and kind == "active_lateral"
      if kind in ("active_front", "stopped_track") or lateral_fault:
        score = min(score, 0.0 if obj.is_agent else 0.5)
      else:
        ignored.append(token)
  return score


def drivable_area_compliance(areas) -> float:
  return 0.0 if areas[:, 1].any() else 1.0


def driving_direction_compliance(scene, coords, areas, version) -> float:
  centre = coords[:, 4]
  progress = np.zeros(len(centre))
  progress[1:] = np.linalg.norm(centre[1:] - centre[:-1], axis=-1)
  for t in range(len(centre)):
    in_intersection = version == "v2" and scene.in_layer(centre[t], "intersection")
    if not areas[t, 2] or in_intersection:
      progress[t] = 0.0
  horizon = int(1.0 / DT)
  worst = max(progress[max(0, t - horizon) : t + 1].sum() for t in range(len(progress)))
  if worst < 2.0:
    return 1.0
  if worst < 6.0:
    return 0.5
  return 0.0


def traffic_light_compliance(scene, polys) -> float:
  for t in range(NUM_POSES + 1):
    occ = scene.observation[t]
    for g in occ.tree.query(polys[t], predicate="intersects"):
      if occ.tokens[g].startswith(RED_LIGHT):
        return 0.0
  return 1.0


def raw_progress(scene, coords) -> float:
  start = scene.centerline.project(Point(coords[0, 4]))
  end = scene.centerline.project(Point(coords[-1, 4]))
  return max(end - start, 0.0)


def time_to_collision(scene, states, coords, areas, version) -> float:
  future = np.arange(0, int(1.0 * 10), 3)
  speeds = np.hypot(states[:, 3], states[:, 4])
  ignored: list[str] = []
  last = NUM_POSES - future.max() if version == "v2" else NUM_POSES
  for t in range(last + 1):
    for k in future:
      shift = np.array([np.cos(states[t, 2]), np.sin(states[t, 2])]) * speeds[t] * k * DT
      poly = Polygon(coords[t, :4] + shift)
      occ = scene.observation[t + k]
      for g in occ.tree.query(poly, predicate="intersects"):
        token = occ.tokens[g]
        if RED_LIGHT in token or token in ignored or speeds[t] < 5e-3:
          continue
        centroid = occ.polygons[g].centroid
        agent_xy = (centroid.x, centroid.y)
        risky_area = areas[t, 0] or areas[t, 1] or scene.in_layer(states[t, :2], "intersection")
        if is_agent_ahead(states[t, :3], agent_xy) or (
          risky_area and not is_agent_behind(states[t, :3], agent_xy)
        ):
          return 0.0
        ignored.append(token)
  return 1.0


def lane_keeping(scene, coords) -> float:
  required = int(np.ceil(2.0 / DT))
  run = 0
  for t in range(NUM_POSES + 1):
    p = Point(coords[t, 4])
    if scene.in_layer(coords[t, 4], "intersection"):
      continue
    run = run + 1 if p.distance(scene.centerline) > 0.5 else 0
    if run >= required:
      return 0.0
  return 1.0


# ----------------------------------------------------------------------------------------------
# Comfort (pdm_comfort_metrics.py)


def _unwrap(h):
  adj = np.zeros_like(h)
  adj[1:] = np.cumsum(np.round(np.diff(h) / (2 * np.pi)))
  return h - 2 * np.pi * adj


def _center_acceleration(states, axis):
  """nuPlan `get_acceleration_shifted` to the box centre: a + d w^2 + d alpha, d = (L, 0)."""
  d = (REAR_AXLE_TO_CENTER, 0.0)[axis]
  return states[:, 5 + axis] + d * states[:, 9] ** 2 + d * states[:, 10]


def _acceleration(states, coordinate, window, center):
  n = len(states)
  if coordinate == "magnitude":
    a = np.hypot(states[:, 5], states[:, 6])
  elif center:
    a = _center_acceleration(states, 0 if coordinate == "x" else 1)
  else:
    a = states[:, 5 if coordinate == "x" else 6]
  return np.round(savgol_filter(a, polyorder=2, window_length=min(window, n)), 8)


def _derivative(y, window, poly, deriv):
  return savgol_filter(y, polyorder=poly, window_length=min(window, len(y)), deriv=deriv, delta=DT)


def _jerk(states, coordinate, window, center):
  a = _acceleration(states, coordinate, 8, center)
  return np.round(_derivative(a, window, 2, 1), 8)


def _yaw(states, deriv, poly):
  # The derivative window is always 5: `_extract_ego_yaw_rate` does not forward its window.
  return np.round(_derivative(_unwrap(states[:, 2]), 5, poly, deriv), 8)


def _within(x, lo, hi):
  return bool(np.all((x > lo) & (x < hi)))


def is_comfortable(states: np.ndarray, version: str) -> bool:
  """All six nuPlan comfort checks; v1 (v1.1) and v2 differ in windows and reference point."""
  n = len(states)
  center = version == "v2"
  acc_window = 8 if center else n  # v1.1 passes window_length=n_time to these checks
  jerk_window = 15 if center else n
  return (
    _within(_acceleration(states, "x", acc_window, center), *LON_ACCEL)
    and _within(_acceleration(states, "y", acc_window, center), -MAX_LAT_ACCEL, MAX_LAT_ACCEL)
    and _within(_jerk(states, "magnitude", jerk_window, center), -MAX_JERK, MAX_JERK)
    and _within(_jerk(states, "x", jerk_window, center), -MAX_LON_JERK, MAX_LON_JERK)
    and _within(_yaw(states, 2, 3), -MAX_YAW_ACCEL, MAX_YAW_ACCEL)
    and _within(_yaw(states, 1, 2), -MAX_YAW_RATE, MAX_YAW_RATE)
  )


def two_frame_extended_comfort(current: np.ndarray, previous: np.ndarray, dt_s=0.5) -> float:
  """`ego_is_two_frame_extended_comfort` on the overlap of two frames `dt_s` apart."""
  k = round(dt_s / DT)
  a, b = current[:-k], previous[k:]

  def feats(s):
    return dict(
      acceleration=_acceleration(s, "magnitude", 8, True),
      jerk=_jerk(s, "magnitude", 15, True),
      yaw_rate=_yaw(s, 1, 2),
      yaw_accel=_yaw(s, 2, 2),
    )

  fa, fb = feats(a), feats(b)
  ok = all(np.sqrt(np.mean((fa[n] - fb[n]) ** 2)) <= EC_THRESHOLDS[n] for n in EC_THRESHOLDS)
  return float(ok)


# ----------------------------------------------------------------------------------------------
# Scoring


def proposal_metrics(scene: Scene, states: np.ndarray, history: bool) -> dict:
  """Every per-proposal sub-metric (EP still raw) of one simulated proposal."""
  v = scene.version
  coords = ego_coords(states)
  polys = [Polygon(c[:4]) for c in coords]
  areas = ego_areas(scene, coords)
  m = dict(
    no_at_fault_collisions=no_at_fault_collision(scene, states, polys, areas),
    drivable_area_compliance=drivable_area_compliance(areas),
    driving_direction_compliance=driving_direction_compliance(scene, coords, areas, v),
    raw_progress=raw_progress(scene, coords),
    time_to_collision_within_bound=time_to_collision(scene, states, coords, areas, v),
  )
  if v == "v1":
    m["comfort"] = float(is_comfortable(states, "v1"))
  else:
    m["traffic_light_compliance"] = traffic_light_compliance(scene, polys)
    m["lane_keeping"] = lane_keeping(scene, coords)
    past = scene.human_past
    if history and len(past):
      m["history_comfort"] = float(is_comfortable(np.concatenate([past, states]), "v2"))
    else:
      m["history_comfort"] = 1.0
  m["areas"] = areas
  return m


def _prod(m, version):
  names = ["no_at_fault_collisions", "drivable_area_compliance"]
  if version == "v2":
    names += ["driving_direction_compliance", "traffic_light_compliance"]
  return float(np.prod([m[n] for n in names]))


def normalised_progress(rows: list[dict], version: str) -> list[float]:
  """EP of the rows of one `score_proposals` call (NAVSIM `_aggregate_pdm_scores`)."""
  prods = np.array([_prod(r, version) for r in rows])
  raw = np.array([r["raw_progress"] for r in rows])
  masked = raw * prods
  norm = masked.max()
  if version == "v1":
    if norm > 5.0:
      return list(masked / norm)
    return list(np.where(prods == 0.0, 0.0, 1.0))
  if norm > 5.0:
    return list(np.clip(raw / norm, 0.0, 1.0))
  return [1.0] * len(rows)


def _weighted_score(m: dict, version: str) -> float:
  if version == "v1":
    w = 5 * m["ego_progress"] + 5 * m["time_to_collision_within_bound"] + 2 * m["comfort"]
    return m["multiplicative_metrics_prod"] * w / 12.0
  num = (
    5 * m["ego_progress"]
    + 5 * m["time_to_collision_within_bound"]
    + 2 * m["lane_keeping"]
    + 2 * m["history_comfort"]
  )
  den = 14.0
  ec = m.get("two_frame_extended_comfort", np.nan)
  if np.isfinite(ec):
    num += 2 * ec
    den += 2.0
  return m["multiplicative_metrics_prod"] * num / den


FILTERED = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "traffic_light_compliance",
  "ego_progress",
  "time_to_collision_within_bound",
  "lane_keeping",
  "history_comfort",
)


def score(
  cache,
  poses: np.ndarray,
  *,
  human_filter: str = "post_fix",
  prev_states: np.ndarray | None = None,
) -> list[dict]:
  """NAVSIM's per-token result for each of P proposals, each scored with PDM-Closed.

  Args:
    cache: metric cache.
    poses: (P, 8, 3) local poses.
    human_filter: "post_fix", "pre_fix" or "off" (v2 original scenes only).
    prev_states: optional (P, 41, 11) simulated states of the frame 0.5 s earlier (EC).

  Returns:
    P dicts of sub-scores, `multiplicative_metrics_prod`, `pdm_score`, `score` and
    `simulated_states`.
  """
  scene = Scene(cache)
  v = scene.version
  poses = np.asarray(poses, dtype=np.float64).reshape(-1, 8, 3)
  ref_states = simulate(
    reference_states(scene.pdm_closed_poses, scene.timestamp_us), scene.ego_state
  )
  ref = proposal_metrics(scene, ref_states, history=True)
  use_filter = v == "v2" and human_filter != "off" and scene.scene_type == 0 and cache.has_human
  human = None
  if use_filter:
    # The human trajectory is simulated and scored on its own (one proposal, no past states).
    h_states = simulate(
      proposal_states(scene.ego_state, scene.human_future, scene.timestamp_us), scene.ego_state
    )
    human = proposal_metrics(scene, h_states, history=False)
    human["ego_progress"] = normalised_progress([human], v)[0]
  out = []
  for p in range(len(poses)):
    states = simulate(
      proposal_states(scene.ego_state, poses[p], scene.timestamp_us), scene.ego_state
    )
    m = proposal_metrics(scene, states, history=True)
    m["ego_progress"] = normalised_progress([ref, m], v)[1]
    m["multiplicative_metrics_prod"] = _prod(m, v)
    if v == "v2":
      m["pdm_score"] = _weighted_score(m, v)
      if prev_states is not None:
        m["two_frame_extended_comfort"] = two_frame_extended_comfort(states, prev_states[p])
      else:
        m["two_frame_extended_comfort"] = np.nan
    m["score"] = _weighted_score(m, v)
    if human is not None:
      changed = False
      for name in FILTERED:
        if human[name] == 0.0 and m[name] != 1.0:
          m[name] = 1.0
          changed = True
      if changed and human_filter == "post_fix":
        m["multiplicative_metrics_prod"] = _prod(m, v)
        m["score"] = _weighted_score(m, v)
    m["simulated_states"] = states
    out.append(m)
  return out


# ----------------------------------------------------------------------------------------------
# PDM-Closed (PDMObservation.update, PDMObjectManager, PDMPath, PDMGenerator, BatchIDMPolicy),
# one lateral path, one step and one proposal at a time. It reads the builder's scene inputs
# (the current frame's objects, the centerline, the red lights) and not our metric cache's
# PDM-Closed arrays; the proposals are scored with the scorer above against PDM-Closed's own
# observation.

IDM = dict(min_gap=1.0, headway=1.5, accel_max=1.5, decel_max=3.0, exponent=10)
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS = (-1.0, 1.0)
TRAJECTORY_POSES = 50
MAX_OBJECTS = {0: 50, 1: 25, 2: 10}  # vehicle, pedestrian, bicycle; static objects: 50
CLASSES = ("vehicle", "pedestrian", "bicycle", "ego")


class ReferencePath:
  """`PDMPath`: scipy's interp1d over cumulative vertex distance, shapely's line projection."""

  def __init__(self, poses):
    from scipy.interpolate import interp1d

    self.poses = [tuple(p) for p in poses]
    arr = np.array(self.poses, dtype=np.float64)
    arr[:, 2] = np.unwrap(arr[:, 2])
    self.states = arr
    self.progress = np.cumsum(np.append(0.0, np.hypot(np.diff(arr[:, 0]), np.diff(arr[:, 1]))))
    self.linestring = LineString(arr[:, :2])
    self.interp = interp1d(self.progress, arr, axis=0)
    self.length = self.progress[-1]

  def interpolate(self, distances):
    out = self.interp(np.clip(distances, 1e-5, self.length))
    out[..., 2] = normalize_angle(out[..., 2])
    out[np.isnan(out)] = 0.0
    return out

  def substring(self, start, end):
    from shapely.ops import substring

    start, end = np.clip(start, 0.0, self.length), np.clip(end, 0.0, self.length)
    inside = (start <= self.progress) & (self.progress <= end)
    if inside.sum() > 1:
      return LineString(self.states[inside, :2])
    return substring(self.linestring, start, end)


def _baseline_headings(line):
  """nuPlan's discrete-path headings: towards the next vertex, the last one repeated."""
  out = []
  for i in range(len(line)):
    j = min(i, len(line) - 2)
    out.append(np.arctan2(line[j + 1][1] - line[j][1], line[j + 1][0] - line[j][0]))
  return out


def _footprint(pose) -> Polygon:
  x, y, h = pose
  return box_polygon(
    x + REAR_AXLE_TO_CENTER * np.cos(h), y + REAR_AXLE_TO_CENTER * np.sin(h), h,
    2 * HALF_LENGTH, 2 * HALF_WIDTH,
  )  # fmt: skip


def closed_loop_observation(inputs, num_steps: int):
  """(per-step OccupancyMap list, objects, collided tokens, red-light tokens) of `update`."""
  frame = inputs.agents[inputs.current]
  ego_pose = inputs.ego_poses[inputs.current]
  centre = np.array(ego_pose[:2]) + REAR_AXLE_TO_CENTER * np.array(
    [np.cos(ego_pose[2]), np.sin(ego_pose[2])]
  )
  static, dynamic = [], {c: [] for c in MAX_OBJECTS}
  for box, vel, tok, name in zip(
    frame.boxes, frame.velocity, frame.track_ids, frame.names, strict=True
  ):
    cls = CLASSES.index(name) if name in CLASSES else len(CLASSES)
    dist = float(np.hypot(box[0] - centre[0], box[1] - centre[1]))
    if name == "ego" or dist > 100.0:
      continue
    (dynamic[cls] if cls in dynamic else static).append((dist, str(tok), box, vel, cls))
  chosen = sorted(static, key=lambda e: e[0])[:50]
  for cls, limit in MAX_OBJECTS.items():
    chosen += sorted(dynamic[cls], key=lambda e: e[0])[:limit]
  objects, movers = {}, []
  for _, tok, box, vel, cls in chosen:
    speed = float(np.hypot(vel[0], vel[1]))
    agent = cls < AGENT_CLASS_COUNT
    objects[tok] = TrackedObject(tok, agent, cls, speed)
    if agent:
      forward = abs(normalize_angle(box[2] - np.arctan2(vel[1], vel[0]))) < np.pi / 2
      heading = box[2] if forward else normalize_angle(box[2] + np.pi)
      movers.append((np.cos(heading) * speed, np.sin(heading) * speed))
    else:
      movers.append((0.0, 0.0))
  headings = {tok: box[2] for _, tok, box, _, _ in chosen}
  red = []
  by_id = {p.id: p for p in inputs.map_polygons if p.kind == "lane_connector"}
  for cid, is_red in inputs.traffic_lights[0] if inputs.traffic_lights else ():
    p = by_id.get(str(cid))
    if is_red and p is not None and p.roadblock_id in inputs.route_roadblock_ids:
      red.append((f"{RED_LIGHT}_{cid}", p.polygon))
  samples = []
  for sample in range(0, 50 + 2, 2):
    tokens, polys = [], []
    for (_, tok, box, _, _), (dx, dy) in zip(chosen, movers, strict=True):
      tokens.append(tok)
      polys.append(box_polygon(box[0] + sample * DT * dx, box[1] + sample * DT * dy, *box[2:]))
    for tok, poly in red:
      tokens.append(tok)
      polys.append(poly)
    samples.append(OccupancyMap(tokens, polys, STRtree(polys, node_capacity=10)))
  maps = [samples[t // 2] for t in range(max(num_steps, 52))]
  ego_poly = _footprint(ego_pose)
  collided = set()
  for g in maps[0].tree.query(ego_poly, predicate="intersects"):
    tok = maps[0].tokens[g]
    if RED_LIGHT in tok and not ego_poly.within(maps[0].polygons[g]):
      continue
    collided.add(tok)
  return maps, objects, collided, headings


def pdm_closed_proposals(inputs, maps, objects, collided, headings):
  """(15, 51, 3) state array after `generate_proposals` (steps 0..40 filled) and a function
  `extend(best)` that runs `generate_trajectory` for the selected proposal."""
  line = np.asarray(inputs.centerline, dtype=np.float64)
  if line.shape[1] == 2:
    line = np.column_stack([line, _baseline_headings(line)])
  base = ReferencePath(line)
  paths = [base]
  for offset in LATERAL_OFFSETS:
    shifted = []
    for x, y, h in base.poses:
      theta = h + np.pi / 2
      shifted.append((x + np.cos(theta) * offset, y + np.sin(theta) * offset, h))
    paths.append(ReferencePath(shifted))
  limit = inputs.speed_limit if inputs.speed_limit is not None else 15.0
  targets = [f * limit for f in SPEED_FRACTIONS]
  proposals = [(lat, lon) for lat in range(len(paths)) for lon in range(len(targets))]
  n, t_all = len(proposals), TRAJECTORY_POSES + 1
  state = np.zeros((n, t_all, 3))
  idm = np.zeros((n, t_all, 2))
  lead = np.zeros((n, t_all, 3))
  corridors = {}
  ego_pose = inputs.ego_poses[inputs.current]
  ego_v = float(inputs.ego_velocity[inputs.current][0])

  def batch(lat):
    return [i for i, (la, _) in enumerate(proposals) if la == lat]

  def corridor(lat, idx0):
    if lat not in corridors:
      start = idm[idx0, 0, 0]
      ahead = paths[lat].substring(start, start + abs(max(targets)) * TRAJECTORY_POSES * DT)
      corridors[lat] = ahead.buffer(HALF_WIDTH, cap_style="square")
    return corridors[lat]

  def update_leads(lat, idcs, t):
    if t % 2:
      for i in idcs:
        lead[i, t] = lead[i, t - 1]
      return
    occ = maps[t]
    hits = [occ.tokens[g] for g in occ.tree.query(corridor(lat, idcs[0]), predicate="intersects")]
    progress = {}
    for tok in hits:
      if tok not in collided:
        poly = occ.polygons[occ.tokens.index(tok)]
        progress[tok] = paths[lat].linestring.project(poly.centroid)
    record = np.zeros(3)
    for i in idcs:
      current = idm[i, t - 1, 0]
      ahead = {tok: p for tok, p in progress.items() if p > current}
      if ahead:
        ego_poly = _footprint(state[i, t - 1])
        dists = [ego_poly.distance(occ.polygons[occ.tokens.index(tok)]) for tok in ahead]
        k = int(np.argmin(dists))
        tok = list(ahead)[k]
        record[0] = current + dists[k]
        if RED_LIGHT not in tok:
          obj = objects[tok]
          if obj.is_agent:
            rel = normalize_angle(headings[tok] - state[i, t - 1, 2])
            record[1] = np.cos(rel) * obj.speed
          else:
            record[1] = 0.0
      else:
        record[0] = paths[lat].length
        record[2] = 2 * HALF_LENGTH / 2
      lead[i, t] = record

  def propagate(idcs, t):
    for i in idcs:
      x, v = idm[i, t - 1]
      x_lead, v_lead, rear = lead[i, t]
      target = targets[proposals[i][1]]
      s_star = (
        IDM["min_gap"]
        + v * IDM["headway"]
        + (v * (v - v_lead)) / (2 * np.sqrt(IDM["accel_max"] * IDM["decel_max"]))
      )
      s_alpha = max(x_lead - x - rear, IDM["min_gap"])
      v_dot = IDM["accel_max"] * (1 - (v / target) ** IDM["exponent"] - (s_star / s_alpha) ** 2)
      v_dot = float(np.clip(v_dot, -IDM["decel_max"], IDM["accel_max"]))
      idm[i, t] = (x + DT * v, v + DT * v_dot)

  def unroll(lat, idcs, steps):
    for t in steps:
      update_leads(lat, idcs, t)
      propagate(idcs, t)
      for i in idcs:
        state[i, t] = paths[lat].interpolate(idm[i, t, 0])

  for lat in range(len(paths)):
    idcs = batch(lat)
    s0 = paths[lat].linestring.project(Point(ego_pose[:2]))
    for i in idcs:
      idm[i, 0] = (s0, ego_v)
      state[i, 0] = paths[lat].interpolate(s0)
    unroll(lat, idcs, range(1, NUM_POSES + 1))

  def extend(best):
    unroll(proposals[best][0], [best], range(NUM_POSES + 1, TRAJECTORY_POSES + 1))
    return state[best].copy()

  return state[:, : NUM_POSES + 1].copy(), extend


def pdm_closed_trajectory(inputs, cache) -> np.ndarray:
  """(51, 3) PDM-Closed trajectory of a token, selected as `AbstractPDMClosedPlanner` does."""
  num_steps = cache.agent_boxes.shape[0]
  maps, objects, collided, headings = closed_loop_observation(inputs, num_steps)
  proposals, extend = pdm_closed_proposals(inputs, maps, objects, collided, headings)
  scene = Scene(cache)
  # The scorer starts with the collided tokens as already hit: leaving them out is the same.
  scene.observation = []
  for occ in maps[:num_steps]:
    keep = [i for i, tok in enumerate(occ.tokens) if tok not in collided]
    if scene.version == "v1":
      keep = [i for i in keep if RED_LIGHT not in occ.tokens[i]]
    polys = [occ.polygons[i] for i in keep]
    scene.observation.append(OccupancyMap([occ.tokens[i] for i in keep], polys, STRtree(polys)))
  scene.objects = objects
  rows = []
  for p in proposals:
    states = np.zeros((NUM_POSES + 1, 11))
    states[:, :3] = p
    rows.append(proposal_metrics(scene, simulate(states, scene.ego_state), history=False))
  progress = normalised_progress(rows, scene.version)
  scores = []
  for m, ep in zip(rows, progress, strict=True):
    m["ego_progress"] = ep
    m["multiplicative_metrics_prod"] = _prod(m, scene.version)
    scores.append(_weighted_score(m, scene.version))
  return extend(int(np.argmax(scores)))
