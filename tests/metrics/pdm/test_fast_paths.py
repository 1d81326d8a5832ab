"""The restructured scorer paths against the straightforward implementations they replaced.

The references below are the previous versions of the simulation (explicit normal equations
per row, horizon sums over ramped velocities at every step), the collision checks (dense
bounding-circle candidates, corner-based separating axes), the map flags (unpacked
point-in-polygon bits) and the PDM-Closed IDM rollout (one path at a time). Random inputs must
give the same values (simulation to rounding, everything discrete exactly), and whole scores of
random proposals must be identical when the references are swapped in.
"""

import numpy as np
import pytest

from drivefuture_jax.geometry import box_corners, local_to_global, normalize_angle, principal_value
from drivefuture_jax.metrics.pdm import (
  cache_builder,
  geometry,
  scorer,
  simulation,
  submetrics,
  toy_scene,
)
from drivefuture_jax.metrics.pdm.metric_cache import INTERSECTION_KIND, NUM_AGENT_CLASSES
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

# ---------------------------------------------------------------------------------------------
# Reference implementations


def ref_fit_velocity_curvature_profiles(
  poses, *, dt=0.1, jerk_penalty=1e-4, curvature_rate_penalty=1e-2
):
  b, n, _ = poses.shape
  m = n - 1
  diff = np.diff(poses, axis=1)
  xy = diff[..., :2]
  dheading = normalize_angle(diff[..., 2])
  heading = poses[:, :-1, 2]
  y = xy.reshape(b, 2 * m)
  col = np.zeros((b, 2 * m))
  col[:, 0::2] = np.cos(heading)
  col[:, 1::2] = np.sin(heading)
  row_step = np.arange(2 * m) // 2
  k = np.arange(m)
  lower = (k[None, :] <= row_step[:, None]).astype(np.float64)
  a_mat = col[..., None] * dt**2 * lower[None]
  a_mat[..., 0] = col * dt
  # NAVSIM's band (its second assignment overwrites the first; see navsim_jerk_band).
  band = -np.eye(m - 2, m - 1)
  band[-1, -1] = 1.0
  r_mat = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)
  a_t = np.swapaxes(a_mat, 1, 2)
  ata = a_t @ a_mat + jerk_penalty * (r_mat.T @ r_mat)[None]
  sol = np.linalg.solve(ata, (a_t @ y[..., None]))[..., 0]
  velocity = simulation._generate_profile(sol[:, 0], sol[:, 1:], dt)
  c_mat = np.tril(np.ones((m, m)))[None].repeat(b, axis=0)
  c_mat[:, :, 0] = velocity * dt
  c_mat[:, 1:, 1:] *= (velocity[:, 1:] * dt**2)[:, :, None]
  q_mat = curvature_rate_penalty * np.eye(m)
  q_mat[0, 0] = simulation.INITIAL_CURVATURE_PENALTY
  c_t = np.swapaxes(c_mat, 1, 2)
  ctc = c_t @ c_mat + q_mat[None]
  csol = np.linalg.solve(ctc, c_t @ dheading[..., None])[..., 0]
  curvature = simulation._generate_profile(csol[:, 0], csol[:, 1:], dt)
  return velocity, curvature


def ref_lateral_lqr(x0, velocity, curvature, *, dt, wheel_base, q_lateral, r_lateral):
  c = dt
  v = velocity
  v_suffix = np.cumsum(v[:, ::-1], axis=1)[:, ::-1]
  v_after = v_suffix - v
  pair = v * v_after
  pair_suffix = np.cumsum(pair[:, ::-1], axis=1)[:, ::-1]
  w_after = pair_suffix - pair
  total_v = v.sum(axis=1)
  total_pair = pair.sum(axis=1)
  a01 = c * total_v
  a12 = c * total_v / wheel_base
  a02 = c**2 / wheel_base * total_pair
  affine = -c * v * curvature
  g0 = (affine * c * v_after).sum(axis=1)
  g1 = affine.sum(axis=1)
  b0 = c * (c**2 / wheel_base * w_after).sum(axis=1)
  b1 = c * (c / wheel_base * v_after).sum(axis=1)
  e0 = x0[:, 0] + a01 * x0[:, 1] + a02 * x0[:, 2] + g0
  e1 = normalize_angle(x0[:, 1] + a12 * x0[:, 2] + g1)
  q0, q1, q2 = q_lateral
  b2 = c * v.shape[1]
  e2 = normalize_angle(x0[:, 2])
  inv = -1.0 / (q0 * b0**2 + q1 * b1**2 + q2 * b2**2 + r_lateral)
  return inv * (q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2)


def ref_simulate(reference, initial_state):
  tracker, bicycle, vehicle = simulation.TrackerConfig(), simulation.BicycleConfig(), PACIFICA
  b, t, _ = reference.shape
  dt = tracker.discretization_time
  horizon = tracker.tracking_horizon
  velocity_profile, curvature_profile = ref_fit_velocity_curvature_profiles(reference)
  n_prof = velocity_profile.shape[1]
  states = np.zeros((b, t, 11))
  states[:, 0] = np.broadcast_to(initial_state, (b, 11))
  accel_gain = dt / (dt + bicycle.accel_time_constant)
  steer_gain = dt / (dt + bicycle.steering_angle_time_constant)
  offsets = np.arange(horizon)
  for idx in range(t - 1):
    cur = states[:, idx]
    ref = reference[:, idx]
    dx, dy = cur[:, 0] - ref[:, 0], cur[:, 1] - ref[:, 1]
    lat_err = -dx * np.sin(ref[:, 2]) + dy * np.cos(ref[:, 2])
    head_err = normalize_angle(cur[:, 2] - ref[:, 2])
    v0 = cur[:, 3]
    ref_idx = min(idx + horizon, n_prof - 1)
    v_ref = velocity_profile[:, ref_idx]
    curv = curvature_profile[:, np.minimum(idx + offsets, ref_idx)]
    stop = (v_ref <= tracker.stopping_velocity) & (v0 <= tracker.stopping_velocity)
    gain_b = horizon * dt
    lqr_accel = -1.0 / (gain_b * 10.0 * gain_b + 1.0) * gain_b * 10.0 * (v0 - v_ref)
    accel_cmd = np.where(stop, -tracker.stopping_proportional_gain * (v0 - v_ref), lqr_accel)
    lin_velocity = v0[:, None] + accel_cmd[:, None] * dt * offsets[None, :]
    x0 = np.stack([lat_err, head_err, cur[:, 7]], axis=-1)
    steer_rate_cmd = ref_lateral_lqr(
      x0,
      lin_velocity,
      curv,
      dt=dt,
      wheel_base=vehicle.wheel_base,
      q_lateral=(1.0, 10.0, 0.0),
      r_lateral=1.0,
    )
    steer_rate_cmd = np.where(stop, 0.0, steer_rate_cmd)
    accel, steer, speed = cur[:, 5], cur[:, 7], cur[:, 3]
    new_accel = accel + accel_gain * (accel_cmd - accel)
    ideal_steer = steer + dt * steer_rate_cmd
    new_steer_rate = (steer + steer_gain * (ideal_steer - steer) - steer) / dt
    nxt = states[:, idx + 1]
    nxt[:, 0] = cur[:, 0] + speed * np.cos(cur[:, 2]) * dt
    nxt[:, 1] = cur[:, 1] + speed * np.sin(cur[:, 2]) * dt
    yaw_rate = speed * np.tan(steer) / vehicle.wheel_base
    nxt[:, 2] = principal_value(cur[:, 2] + yaw_rate * dt)
    nxt[:, 3] = speed + new_accel * dt
    nxt[:, 7] = np.clip(steer + new_steer_rate * dt, -np.pi / 3, np.pi / 3)
    nxt[:, 9] = nxt[:, 3] * np.tan(nxt[:, 7]) / vehicle.wheel_base
    nxt[:, 5] = new_accel
    nxt[:, 10] = (nxt[:, 9] - cur[:, 9]) / dt
    nxt[:, 8] = new_steer_rate
  return states


def ref_ego_areas(coords, states, cache):
  pts = np.concatenate([coords, states[..., None, :2]], axis=-2)
  in_lane = geometry.points_in_polygons(cache.lanes, pts)
  in_drv = geometry.points_in_polygons(cache.drivable, pts)
  corners_lane = in_lane[..., :4, :]
  n_corners = corners_lane.sum(axis=-2)
  multiple = ((n_corners > 0).sum(-1) > 1) & np.all(n_corners != 4, axis=-1)
  corner_ok = in_drv[..., :4, :].any(-1) | corners_lane.any(-1)
  is_inter = cache.drivable_kind == INTERSECTION_KIND
  return dict(
    multiple_lanes=multiple,
    non_drivable_area=corner_ok.sum(-1) < 4,
    oncoming_traffic=~(in_lane[..., 4, :] & cache.lane_on_route).any(-1),
    intersection=(in_drv[..., 4, :] & is_inter).any(-1),
    rear_axle_in_intersection=(in_drv[..., 5, :] & is_inter).any(-1),
  )


def _ref_candidates(ego_centers, ego_radius, agent_centers, agent_radius, agent_valid, mask=None):
  dx = ego_centers[:, :, None, 0] - agent_centers[None, :, :, 0]
  dy = ego_centers[:, :, None, 1] - agent_centers[None, :, :, 1]
  reach = (ego_radius + agent_radius)[None] + 1e-6
  close = (dx * dx + dy * dy <= reach * reach) & agent_valid[None]
  if mask is not None:
    close &= mask[:, :, None]
  return np.nonzero(close)


def _ref_first_contact(hit_p, hit_a, order):
  if len(hit_p) == 0:
    return np.zeros((0,), dtype=np.int64)
  idx = np.lexsort((order, hit_a, hit_p))
  pair = hit_p[idx].astype(np.int64) * (int(hit_a.max()) + 1) + hit_a[idx]
  keep = np.ones(len(idx), dtype=bool)
  keep[1:] = pair[1:] != pair[:-1]
  return idx[keep]


def ref_no_at_fault_collision(states, coords, areas, cache):
  p, t = states.shape[:2]
  boxes, valid = cache.agent_boxes[:t], cache.agent_valid[:t]
  nc = np.ones(p)
  if boxes.shape[1] == 0:
    return nc
  agent_corners = box_corners(*np.moveaxis(boxes, -1, 0))
  agent_r = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])
  ego_r = 0.5 * np.hypot(PACIFICA.length, PACIFICA.width)
  ip, it, ia = _ref_candidates(coords[:, :, 4], ego_r, boxes[..., :2], agent_r, valid)
  ego_box = coords[ip, it, :4]
  hit = geometry.boxes_intersect(ego_box, agent_corners[it, ia])
  ip, it, ia, ego_box = ip[hit], it[hit], ia[hit], ego_box[hit]
  if len(ip) == 0:
    return nc
  sel = _ref_first_contact(ip, ia, it)
  ip, it, ia, ego_box = ip[sel], it[sel], ia[sel], ego_box[sel]
  st = states[ip, it]
  ego_speed = np.hypot(st[:, 3], st[:, 4])
  is_agent = cache.agent_class[ia] < NUM_AGENT_CLASSES
  track_speed = np.linalg.norm(cache.agent_velocity[it, ia], axis=-1)
  track_stopped = ~is_agent | (track_speed <= submetrics.STOPPED_SPEED_COLLISION)
  angle = submetrics._relative_angle(st[:, :2], st[:, 2], boxes[it, ia, :2])
  front = geometry.segment_intersects_box(ego_box[:, 0], ego_box[:, 3], agent_corners[it, ia])
  ego_stopped = ego_speed <= submetrics.STOPPED_SPEED_COLLISION
  active = ~ego_stopped & ~track_stopped & ~(angle > submetrics.BEHIND_ANGLE)
  risky = areas["multiple_lanes"][ip, it] | areas["non_drivable_area"][ip, it]
  at_fault = (active & front) | (~ego_stopped & track_stopped) | (active & ~front & risky)
  np.minimum.at(nc, ip[at_fault], np.where(is_agent, 0.0, 0.5)[at_fault])
  return nc


def ref_time_to_collision(states, coords, areas, cache, *, num_eval_steps):
  p = states.shape[0]
  offsets = np.arange(0, 10, 3)
  obs_t = cache.agent_boxes.shape[0]
  ttc = np.ones(p)
  a = cache.agent_boxes.shape[1]
  if a == 0:
    return ttc
  target = np.arange(num_eval_steps)[:, None] + offsets[None]
  usable = target < obs_t
  target_c = np.minimum(target, obs_t - 1)
  speed = np.hypot(states[:, :num_eval_steps, 3], states[:, :num_eval_steps, 4])
  heading = states[:, :num_eval_steps, 2]
  dxy = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
  shift = dxy[:, :, None, :] * (offsets * 0.1)[None, None, :, None]
  proj = coords[:, :num_eval_steps, None, :4] + shift[..., None, :]
  proj_center = coords[:, :num_eval_steps, None, 4] + shift
  boxes = cache.agent_boxes[target_c]
  valid = cache.agent_valid[target_c] & usable[..., None]
  agent_r = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])
  ego_r = 0.5 * np.hypot(PACIFICA.length, PACIFICA.width)
  s_, k_ = proj_center.shape[1:3]
  ip, isk, ia = _ref_candidates(
    proj_center.reshape(p, s_ * k_, 2),
    ego_r,
    boxes[..., :2].reshape(s_ * k_, a, 2),
    agent_r.reshape(s_ * k_, a),
    valid.reshape(s_ * k_, a),
    np.repeat(speed >= 5e-3, k_, axis=1),
  )
  i_s, i_k = np.divmod(isk, k_)
  agent_corners = box_corners(*np.moveaxis(boxes[i_s, i_k, ia], -1, 0))
  hit = geometry.boxes_intersect(proj[ip, i_s, i_k], agent_corners)
  ip, i_s, i_k, ia, isk = ip[hit], i_s[hit], i_k[hit], ia[hit], isk[hit]
  if len(ip) == 0:
    return ttc
  sel = _ref_first_contact(ip, ia, isk)
  ip, i_s, i_k, ia = ip[sel], i_s[sel], i_k[sel], ia[sel]
  st = states[ip, i_s]
  angle = submetrics._relative_angle(st[:, :2], st[:, 2], boxes[i_s, i_k, ia, :2])
  risky = (
    areas["multiple_lanes"][ip, i_s]
    | areas["non_drivable_area"][ip, i_s]
    | areas["rear_axle_in_intersection"][ip, i_s]
  )
  fail = (angle < submetrics.AHEAD_ANGLE) | (risky & ~(angle > submetrics.BEHIND_ANGLE))
  ttc[ip[fail]] = 0.0
  return ttc


# ---------------------------------------------------------------------------------------------
# Random inputs


def _random_references(rng, b, *, stopped=0):
  state = np.zeros((b, 11))
  state[:, :2] = rng.normal(size=(b, 2)) * 1e3
  state[:, 2] = rng.uniform(-np.pi, np.pi, b)
  state[:, 3] = rng.uniform(0, 15, b)
  state[:, 5] = rng.normal(size=b)
  state[:, 7] = rng.normal(size=b) * 0.1
  t = np.arange(1, 9) * 0.5
  speed = rng.uniform(0, 16, b)
  lat = rng.uniform(-4, 4, b)
  head = np.cumsum(rng.normal(size=(b, 8)) * 0.2, axis=1)
  poses = np.stack([speed[:, None] * t, lat[:, None] * np.minimum(t, 1.0), head], -1)
  poses[:stopped] = rng.normal(size=(stopped, 8, 3)) * 0.01
  state[:stopped, 3] = rng.uniform(0, 0.3, stopped)
  glob = local_to_global(poses, state[:, None, :3])
  return simulation.interpolate_poses(glob, state[:, :3]), state


def _random_scene(rng, num_agents=12):
  agents = []
  for i in range(num_agents):
    lane = int(rng.integers(0, 2))
    agents.append(
      dict(
        x=float(rng.uniform(-30, 90)),
        y=float(rng.normal(0.0 if lane == 0 else 3.5, 0.5)),
        heading=float(rng.normal(0.0 if lane == 0 else np.pi, 0.3)),
        length=float(rng.uniform(0.5, 6.0)),
        width=float(rng.uniform(0.5, 2.5)),
        vx=float(rng.uniform(0, 12)) * (1 - 2 * lane),
        vy=float(rng.normal(0, 0.3)),
        track_id=f"t{i}",
        name=["vehicle", "pedestrian", "traffic_cone", "barrier"][i % 4],
      )
    )
  inputs = toy_scene.straight_road_inputs(
    agents=agents,
    red_light_x=(40.0, 45.0),
    intersection_x=(45.0, 70.0),
    speed=float(rng.uniform(2, 12)),
  )
  return cache_builder.build_metric_cache(inputs, radius=70.0)


def _random_proposals(rng, p):
  t = np.arange(1, 9) * 0.5
  speed = rng.uniform(0, 15, p)
  lat = rng.uniform(-3, 5, p)
  head = np.cumsum(rng.normal(size=(p, 8)) * 0.05, axis=1)
  poses = np.stack([speed[:, None] * t, lat[:, None] * np.minimum(t, 1.0), head], -1)
  poses[: p // 10] = 0.0
  return poses


# ---------------------------------------------------------------------------------------------
# Tests


def test_velocity_curvature_fit_matches_reference():
  rng = np.random.default_rng(10)
  ref, _ = _random_references(rng, 64, stopped=8)
  got = simulation.fit_velocity_curvature_profiles(ref)
  expect = ref_fit_velocity_curvature_profiles(ref)
  for g, e in zip(got, expect, strict=True):
    np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("q_steer", [0.0, 0.7])
def test_lateral_lqr_polynomial_matches_horizon_sums(q_steer):
  rng = np.random.default_rng(11)
  b, h, dt, wb = 200, 10, 0.1, 3.089
  x0 = rng.normal(size=(b, 3)) * 0.3
  v0 = rng.uniform(0, 20, b)
  u = rng.normal(size=b) * 0.3
  k = rng.normal(size=(b, h)) * 0.05
  velocity = v0[:, None] + u[:, None] * np.arange(h)[None]
  q = (1.0, 10.0, q_steer)
  expect = ref_lateral_lqr(x0, velocity, k, dt=dt, wheel_base=wb, q_lateral=q, r_lateral=1.0)
  lin, curv = simulation._lateral_operators(h, dt, wb)
  monomials = np.stack([v0, u, v0 * v0, u * v0, u * u], -1)
  got = simulation._lateral_lqr(
    x0[:, 0],
    x0[:, 1],
    x0[:, 2],
    monomials,
    k @ curv,
    lin,
    horizon_time=h * dt,
    q_lateral=q,
    r_lateral=1.0,
  )
  np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-12)


def test_simulate_matches_reference():
  rng = np.random.default_rng(12)
  ref, state = _random_references(rng, 96, stopped=10)
  got = simulation.simulate(ref, state)
  expect = ref_simulate(ref, state)
  np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-9)


def test_simulate_rows_do_not_depend_on_padding():
  """Each row is tracked on its own: the padded rows of the compiled loop change nothing.

  To rounding only: the matrix products of the profile fit (BLAS) block by the row count.
  """
  rng = np.random.default_rng(21)
  ref, state = _random_references(rng, 19, stopped=3)
  whole = simulation.simulate(ref, state)  # 19 rows run padded to 24
  for rows in (slice(0, 1), slice(3, 16), slice(11, 19)):
    got = simulation.simulate(ref[rows], state[rows])
    np.testing.assert_allclose(got, whole[rows], rtol=1e-12, atol=1e-12)
  buckets = [simulation._row_bucket(b) for b in (1, 3, 8, 9, 16, 17, 100)]
  assert buckets == [1, 4, 8, 16, 16, 24, 104]
  assert simulation.simulate(ref[:0], state[:0]).shape == (0, ref.shape[1], 11)


def test_oriented_boxes_intersect_matches_corner_test():
  rng = np.random.default_rng(13)
  n = 50_000
  a = rng.uniform([-3, -3, -4, 0.5, 0.5], [3, 3, 4, 6, 3], size=(n, 5))
  b = rng.uniform([-3, -3, -4, 0.0, 0.0], [3, 3, 4, 6, 3], size=(n, 5))
  b[:500, 3] = 0.0
  b[500:1000, 4] = 0.0
  expect = geometry.boxes_intersect(box_corners(*a.T), box_corners(*b.T))
  got = geometry.oriented_boxes_intersect(
    b[:, 0] - a[:, 0],
    b[:, 1] - a[:, 1],
    np.cos(a[:, 2]),
    np.sin(a[:, 2]),
    a[:, 3] / 2,
    a[:, 4] / 2,
    np.cos(b[:, 2]),
    np.sin(b[:, 2]),
    b[:, 3] / 2,
    b[:, 4] / 2,
  )
  np.testing.assert_array_equal(got, expect)
  assert 0.2 < expect.mean() < 0.8


def test_packed_points_in_polygons_match_unpacked():
  rng = np.random.default_rng(14)
  rings = []
  for _ in range(70):  # two words of bits
    c = rng.uniform(-30, 30, 2)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 7))
    rad = rng.uniform(1, 8, 7)
    rings.append(c + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1))
  edges, bbox = geometry.pad_polygons(rings)
  raster = geometry.rasterize_polygons(
    edges, bbox, origin=np.array([-35.0, -35.0]), size=(120, 140), resolution=0.5
  )
  pts = rng.uniform(-40, 40, size=(3, 500, 2))
  expect = geometry.points_in_polygons(raster, pts)
  words = geometry.points_in_polygons_packed(raster, pts)
  bits = np.unpackbits(words.astype("<u8").view(np.uint8), axis=-1, bitorder="little")
  np.testing.assert_array_equal(bits[..., :70].astype(bool), expect)
  mask = geometry.polygon_mask(np.arange(70) % 3 == 0)
  sel = ((words & mask) != 0).any(-1)
  np.testing.assert_array_equal(sel, expect[..., ::3].any(-1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_areas_and_collisions_match_reference(seed):
  rng = np.random.default_rng(20 + seed)
  cache = _random_scene(rng)
  poses = _random_proposals(rng, 80)
  states = scorer.simulate_poses(cache, poses)
  coords = submetrics.ego_coords(states)
  areas = submetrics.ego_areas(coords, states, cache)
  expect = ref_ego_areas(coords, states, cache)
  for k, v in expect.items():
    np.testing.assert_array_equal(areas[k], v, err_msg=k)
  nc, _ = submetrics.no_at_fault_collision(states, coords, areas, cache)
  np.testing.assert_array_equal(nc, ref_no_at_fault_collision(states, coords, areas, cache))
  ttc = submetrics.time_to_collision(states, coords, areas, cache, num_eval_steps=32)
  expect_ttc = ref_time_to_collision(states, coords, areas, cache, num_eval_steps=32)
  np.testing.assert_array_equal(ttc, expect_ttc)
  assert (nc < 1).any() and (ttc == 0).any() and (ttc == 1).any()


# Columns that carry the simulation's rounding; every other column is compared exactly.
CONTINUOUS = ("simulated_states", "raw_progress", "ego_progress", "pdm_score", "score")


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_scores_match_reference_pipeline(version, monkeypatch):
  rng = np.random.default_rng(40 if version == "v2" else 41)
  if version == "v2":
    caches = [_random_scene(rng) for _ in range(2)]
  else:
    inputs = toy_scene.straight_road_inputs(
      agents=[dict(x=30.0, y=0.0, track_id="a"), dict(x=15.0, y=3.5, vx=-8.0, track_id="b")],
      red_light_x=(40.0, 45.0),
    )
    caches = [cache_builder.build_metric_cache(inputs, version="v1", radius=70.0)]
  poses = [_random_proposals(rng, 60) for _ in caches]
  cfg = scorer.ScorerConfig(version=version)
  got = scorer.score_batch(caches, poses, config=cfg)
  monkeypatch.setattr(simulation, "simulate", lambda ref, init, **kw: ref_simulate(ref, init))
  monkeypatch.setattr(submetrics, "ego_areas", ref_ego_areas)
  monkeypatch.setattr(
    submetrics,
    "no_at_fault_collision",
    lambda s, c, a, cache: (ref_no_at_fault_collision(s, c, a, cache), None),
  )
  monkeypatch.setattr(
    submetrics,
    "time_to_collision",
    lambda s, c, a, cache, num_eval_steps, **kw: ref_time_to_collision(
      s, c, a, cache, num_eval_steps=num_eval_steps
    ),
  )
  expect = scorer.score_batch(caches, poses, config=cfg)
  for g, e in zip(got, expect, strict=True):
    for k, v in e.items():
      if k in CONTINUOUS:
        np.testing.assert_allclose(g[k], v, rtol=1e-9, atol=1e-9, err_msg=k)
      else:
        np.testing.assert_array_equal(g[k], v, err_msg=k)
  scores = np.concatenate([g["score"] for g in got])
  assert len(np.unique(scores)) > 5


def test_cache_build_matches_reference_simulation(monkeypatch):
  rng = np.random.default_rng(50)
  inputs = toy_scene.straight_road_inputs(
    agents=[
      dict(x=float(x), y=0.0, vx=3.0, track_id=f"a{i}")
      for i, x in enumerate(rng.uniform(10, 80, 4))
    ],
    red_light_x=(60.0, 65.0),
  )
  got = cache_builder.build_metric_cache(inputs, radius=70.0)
  monkeypatch.setattr(simulation, "simulate", lambda ref, init, **kw: ref_simulate(ref, init))
  expect = cache_builder.build_metric_cache(inputs, radius=70.0)
  np.testing.assert_array_equal(got.pdm_closed_poses, expect.pdm_closed_poses)
