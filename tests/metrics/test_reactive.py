"""Reactive IDM traffic (NAVSIM's two-stage `NavsimIDMTrafficAgents`) on hand-built scenes.

Straight road along +x (ego lane y in [-1.75, 1.75] with its baseline at y = 0); the ego starts
at x = 0 with 10 m/s. Vehicles snap to the lane baseline and follow it with IDM.
"""

import numpy as np
import pytest

from drivefuture_jax.data.navsim import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.metrics.pdm import builder, evaluate, geometry, reactive, scorer, toy_scene
from drivefuture_jax.metrics.pdm.simulation import PACIFICA
from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses as cv

REACTIVE = scorer.ScorerConfig(traffic="reactive_idm")


def _cache(agents):
  inputs = toy_scene.straight_road_inputs(agents=agents)
  return builder.build_metric_cache(inputs, radius=70.0)


def _stop_poses():
  """Brakes from 10 m/s to a standstill near x = 6 m."""
  x = np.minimum(np.cumsum(np.maximum(10.0 - 4.0 * np.arange(1, 9) * 0.5, 0.0) * 0.5), 6.0)
  return np.stack([x, np.zeros(8), np.zeros(8)], -1)


def _ego_boxes(states):
  """(R, T, 4, 2) true ego footprints."""
  from drivefuture_jax.metrics.pdm.submetrics import ego_coords

  return ego_coords(states)[..., :4, :]


def _overlaps(states, boxes, valid):
  """(R,) any step where an agent box overlaps the ego: boxes (R, T, A, 5)."""
  corners = geometry.box_corners(*np.moveaxis(boxes, -1, 0))
  hit = geometry.boxes_intersect(_ego_boxes(states)[:, :, None], corners) & valid
  return hit.any((1, 2))


def test_follower_brakes_for_stopping_ego_where_log_replay_collides():
  cache = _cache([dict(x=-35.0, y=0.0, vx=11.0, track_id="rear", name="vehicle")])
  assert cache.idm_mode[0] == reactive.MODE_IDM
  states = scorer.simulate_poses(cache, _stop_poses())
  boxes, _, valid = reactive.simulate(cache, states)
  assert not _overlaps(states, boxes, valid)[0]
  log = np.broadcast_to(cache.agent_boxes, boxes.shape)
  assert _overlaps(states, log, cache.agent_valid[None])[0]
  # The follower slowed down; the stopped ego is rear-ended only in log replay, where NAVSIM's
  # rules call it not at fault (ego stopped): NC stays 1 in both modes.
  assert np.hypot(*_[0, -1, 0]) < 11.0
  rep = scorer.score(cache, _stop_poses(), config=REACTIVE)
  log_rep = scorer.score(cache, _stop_poses())
  assert rep["no_at_fault_collisions"][0] == 1.0 and log_rep["no_at_fault_collisions"][0] == 1.0


def test_follower_keeps_idm_spacing_behind_slow_leader():
  agents = [
    dict(x=45.0, y=0.0, vx=2.0, track_id="lead", name="vehicle"),
    dict(x=20.0, y=0.0, vx=6.0, track_id="follow", name="vehicle"),
  ]
  cache = _cache(agents)
  states = scorer.simulate_poses(cache, _stop_poses())
  boxes, vel, valid = reactive.simulate(cache, states)
  assert valid[0, 1:].all()
  gap = boxes[0, :, 0, 0] - boxes[0, :, 1, 0] - 4.5
  assert gap.min() > 0.0, gap
  # The follower brakes below its initial speed to open the desired IDM gap.
  speed = np.hypot(vel[0, :, 1, 0], vel[0, :, 1, 1])
  assert speed[1:].min() < 5.0
  assert np.all(np.abs(boxes[0, 1:, :, 1]) < 1e-9)  # snapped to the baseline


def test_pedestrian_is_replayed():
  agents = [
    dict(x=20.0, y=-4.0, vy=1.0, track_id="ped", name="pedestrian", length=0.6, width=0.6),
    dict(x=40.0, y=0.0, vx=5.0, track_id="car", name="vehicle"),
  ]
  cache = _cache(agents)
  assert list(cache.idm_mode) == [reactive.MODE_REPLAY, reactive.MODE_IDM]
  states = scorer.simulate_poses(cache, cv(10.0))
  boxes, _, valid = reactive.simulate(cache, states)
  np.testing.assert_array_equal(boxes[0, :, 0], cache.agent_boxes[:, 0])
  np.testing.assert_array_equal(valid[0, :, 0], cache.agent_valid[:, 0])


def test_reactive_equals_log_replay_without_vehicles():
  agents = [
    dict(x=30.0, y=-1.0, vy=0.5, track_id="ped", name="pedestrian", length=0.6, width=0.6),
    dict(x=60.0, y=0.5, track_id="cone", name="traffic_cone", length=0.5, width=0.5),
  ]
  cache = _cache(agents)
  poses = np.stack([cv(10.0), cv(5.0), _stop_poses()])
  a = scorer.score(cache, poses)
  b = scorer.score(cache, poses, config=REACTIVE)
  for k, v in a.items():
    np.testing.assert_array_equal(v, b[k], err_msg=k)


def test_batched_equals_one_by_one():
  agents = [
    dict(x=-25.0, y=0.0, vx=10.0, track_id="rear", name="vehicle"),
    dict(x=35.0, y=0.0, vx=4.0, track_id="lead", name="vehicle"),
    dict(x=15.0, y=3.5, vx=-8.0, heading=np.pi, track_id="oncoming", name="vehicle"),
  ]
  cache = _cache(agents)
  poses = np.stack([cv(10.0), cv(6.0), _stop_poses(), cv(12.0)])
  batch = scorer.score(cache, poses, config=REACTIVE)
  for i in range(len(poses)):
    one = scorer.score(cache, poses[i], config=REACTIVE)
    for k in ("score", "no_at_fault_collisions", "ego_progress", "time_to_collision_within_bound"):
      np.testing.assert_allclose(batch[k][i], one[k][0], err_msg=k, rtol=0, atol=1e-12)


def test_ego_box_is_centred_on_the_rear_axle_and_config_is_checked():
  assert PACIFICA.rear_axle_to_center > 1.0
  with pytest.raises(ValueError, match="traffic"):
    scorer.ScorerConfig(traffic="idm")


def test_two_stage_cli_reports_traffic(tmp_path):
  root = tmp_path / "world"
  generate(
    root,
    num_logs=1,
    seed=5,
    image_size=(32, 18),
    frames_per_log=18,
    num_hard_logs=1,
    groups_per_log=1,
    pairs_per_group=1,
  )
  paths = NavsimPaths(
    openscene_data_root=root / "openscene",
    nuplan_maps_root=root / "maps",
    navsim_exp_root=root / "exp",
  )
  split = resolve_split("synthetic_hard_two_stage", paths)
  loader = split.scene_loader(paths, sensors=False)
  preds = {}
  for t in loader.tokens:
    scene = loader.get_scene(t)
    speed = float(np.hypot(*scene.current_frame.ego_velocity))
    preds[t] = cv(speed)
  out = evaluate.score_predictions(
    split, preds, metric="epdms", output_dir=tmp_path / "a", paths=paths, progress=False
  )
  assert out["traffic"] == "reactive_idm" and out["valid"] == len(loader.tokens)
  assert np.isfinite(out["score"])
  forced = evaluate.score_predictions(
    split,
    preds,
    metric="epdms",
    output_dir=tmp_path / "b",
    paths=paths,
    progress=False,
    traffic="log_replay",
  )
  assert forced["traffic"] == "log_replay"
  import json

  assert json.loads((tmp_path / "a" / "summary.json").read_text())["traffic"] == "reactive_idm"


# Hand-built rules and an independent per-rollout shapely implementation of NAVSIM's semantics.

C = reactive.ReactiveConfig()


def _states(x, y, heading, speed, r=1, t=41):
  """(R, T, 11) constant ego states (rear axle at x, y) with the given speed along heading."""
  s = np.zeros((r, t, 11))
  s[..., 0], s[..., 1], s[..., 2] = x, y, heading
  s[..., 3] = speed
  return s


def _idm_speed(v, gap, lead_v, rear, target=10.0):
  s_star = C.min_gap_to_lead_agent + v * C.headway_time + v * (v - lead_v) / (2 * np.sqrt(2.0))
  s_alpha = max(gap - rear, C.min_gap_to_lead_agent)
  acc = C.accel_max * (1 - (v / target) ** 4 - (s_star / s_alpha) ** 2)
  return max(v + C.dt * float(np.clip(acc, -C.decel_max, C.accel_max)), 0.0)


def test_later_vehicle_sees_the_updated_footprint_of_an_earlier_one():
  # Oncoming lane (heading pi, y = 3.5): the leader (agent 0) moves first within each step.
  agents = [
    dict(x=40.0, y=3.5, heading=np.pi, vx=-5.0, track_id="lead", name="vehicle"),
    dict(x=62.0, y=3.5, heading=np.pi, vx=-6.0, track_id="follow", name="vehicle"),
  ]
  cache = _cache(agents)
  assert list(cache.idm_mode) == [reactive.MODE_IDM, reactive.MODE_IDM]
  length = cache.idm_box[0, 3]
  _, vel, _ = reactive.simulate(cache, _states(0.0, 0.0, 0.0, 0.0))
  lead_prog, end = cache.idm_progress[0], cache.idm_path_length[0]
  v_lead = _idm_speed(5.0, end - lead_prog, 0.0, length / 2)
  # The follower's own geometry is its snapped box; the leader's is its new projected footprint,
  # whose rear is the leader's box rear after its move (polygon distance along the lane).
  gap_seq = (62.0 - length / 2) - (40.0 - C.dt * 5.0 + length / 2)
  gap_sim = (62.0 - length / 2) - (40.0 + length / 2)
  seq = _idm_speed(6.0, gap_seq, v_lead, 0.0)
  sim = _idm_speed(6.0, gap_sim, 5.0, 0.0)
  got = np.hypot(*vel[0, 1, 1])
  np.testing.assert_allclose(got, seq, atol=1e-9)
  assert abs(seq - sim) > 1e-4
  np.testing.assert_allclose(np.hypot(*vel[0, 1, 0]), v_lead, atol=1e-9)


def test_ego_cutting_in_leads_by_polygon_distance():
  import shapely

  cache = _cache([dict(x=-12.0, y=0.0, vx=4.0, track_id="car", name="vehicle")])
  assert cache.idm_mode[0] == reactive.MODE_IDM
  # The ego stands slanted across the lane ahead; NAVSIM centres its box on the rear axle.
  ego = _states(5.0, 1.6, -0.4, 3.0)
  _, vel, _ = reactive.simulate(cache, ego)
  car = shapely.box(-12.0 - 2.25, -1.0, -12.0 + 2.25, 1.0)
  box = geometry.box_corners(5.0, 1.6, -0.4, PACIFICA.length, PACIFICA.width)
  gap = car.distance(shapely.Polygon(box))
  assert tuple(cache.idm_box[0, 3:]) == (4.5, 2.0)
  expected = _idm_speed(4.0, gap, 3.0 * np.cos(-0.4), 0.0)
  assert 3.8 < expected < 4.1  # not clipped, so the gap decides
  np.testing.assert_allclose(np.hypot(*vel[0, 1, 0]), expected, atol=1e-9)
  # Moved off the lane the ego no longer meets the corridor: free road.
  _, free, _ = reactive.simulate(cache, _states(5.0, 6.0, -0.4, 3.0))
  end = cache.idm_path_length[0] - cache.idm_progress[0]
  np.testing.assert_allclose(np.hypot(*free[0, 1, 0]), _idm_speed(4.0, end, 0.0, 2.25))
  assert abs(expected - _idm_speed(4.0, end, 0.0, 2.25)) > 1e-3


def test_vehicles_beyond_the_radius_leave_for_good():
  cache = _cache([dict(x=90.0, y=0.0, vx=12.0, track_id="away", name="vehicle")])
  boxes, _, valid = reactive.simulate(cache, _states(0.0, 0.0, 0.0, 0.0))
  v = valid[0, :, 0]
  k = int(np.argmin(v))
  assert k > 1 and not v[k:].any() and v[:k].all()
  # Removed at step k: its pose after step k - 1 is beyond 100 m of the ego (rear axle).
  assert boxes[0, k - 1, 0, 0] > 100.0 >= boxes[0, k - 2, 0, 0]


def test_parked_vehicle_off_the_lanes_stands_still():
  agents = [
    dict(x=30.0, y=-8.0, track_id="parked", name="vehicle"),
    dict(x=40.0, y=-8.0, vx=3.0, track_id="moving", name="vehicle"),
  ]
  cache = _cache(agents)
  assert cache.idm_parked[0] and not cache.idm_parked[1]
  boxes, _, valid = reactive.simulate(cache, _states(0.0, 0.0, 0.0, 5.0))
  assert valid[0, :, 0].all() and not valid[0, 1:, 1].any()
  np.testing.assert_array_equal(boxes[0, :, 0], np.broadcast_to(cache.agent_boxes[0, 0], (41, 5)))


def _reference(cache, ego_states):
  """NAVSIM's reactive traffic with shapely, one rollout and one vehicle at a time (no joins)."""
  import shapely
  from shapely.geometry import LineString, Polygon

  idm = [int(i) for i in np.flatnonzero(cache.idm_mode == reactive.MODE_IDM)]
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
    return Polygon(geometry.box_corners(x, y, h, ln, wd))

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
          new_v = _idm_speed(vel[i], min(d), lead_v, 0.0, cache.idm_target_velocity[i])
        else:
          rest = cum[i][-1] - prog[i]
          new_v = _idm_speed(vel[i], rest, 0.0, ln / 2, cache.idm_target_velocity[i])
        prog[i] += C.dt * vel[i]
        vel[i] = new_v
        foot = line(i, prog[i] - ln / 2, prog[i] + ln / 2 + vel[i] * C.headway_time)
        here = box(*pose(i, prog[i]), ln, wd)
        occ[i] = shapely.union(foot.buffer(wd / 2, cap_style="flat"), here)
      steps.append({i: (*pose(i, prog[i]), vel[i]) for i in agents})
    out.append(steps)
  return out


def _random_cache(rng):
  """Straight lanes at random angles through a common region, vehicles snapped onto them."""
  import types

  lanes = []
  for _ in range(3):
    ang = rng.uniform(-np.pi, np.pi)
    c = rng.uniform(-8, 8, 2)
    d = np.array([np.cos(ang), np.sin(ang)])
    a, b = c - 60 * d, c + 60 * d
    lanes.append(np.array([[*a, ang], [*b, ang]]))
  boxes, paths, prog, speed = [], [], [], []
  for k in range(rng.integers(4, 8)):
    lane = lanes[k % 3]
    s = rng.uniform(20, 90)
    d = lane[1, :2] - lane[0, :2]
    xy = lane[0, :2] + s * d / np.linalg.norm(d)
    boxes.append([*xy, lane[0, 2], rng.uniform(4, 5), rng.uniform(1.8, 2.2)])
    paths.append(lane)
    prog.append(s)
    speed.append(rng.uniform(0, 12))
  a = len(boxes)
  boxes = np.array(boxes)
  return types.SimpleNamespace(
    token="random",
    idm_mode=np.full(a, reactive.MODE_IDM, dtype=np.int8),
    idm_path=np.stack(paths),
    idm_path_length=np.full(a, 120.0),
    idm_progress=np.array(prog),
    idm_speed=np.array(speed),
    idm_target_velocity=np.full(a, 10.0),
    idm_box=boxes,
    idm_parked=np.zeros(a, dtype=bool),
    agent_boxes=np.broadcast_to(boxes, (41, a, 5)).copy(),
    agent_velocity=np.zeros((41, a, 2)),
    agent_valid_raw=np.ones((41, a), dtype=bool),
  )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simulate_matches_per_rollout_shapely_reference(seed):
  rng = np.random.default_rng(seed)
  cache = _random_cache(rng)
  r = 3
  t = 41
  states = np.zeros((r, t, 11))
  for k in range(r):
    h = rng.uniform(-np.pi, np.pi)
    v = rng.uniform(0, 8)
    start = rng.uniform(-15, 15, 2)
    tt = np.arange(t) * 0.1
    states[k, :, 0] = start[0] + v * np.cos(h) * tt
    states[k, :, 1] = start[1] + v * np.sin(h) * tt
    states[k, :, 2] = h
    states[k, :, 3] = v
  boxes, vel, valid = reactive.simulate(cache, states)
  ref = _reference(cache, states)
  for k in range(r):
    # Step 0 is the logged frame in both.
    for step, agents in enumerate(ref[k][1:], start=1):
      assert set(np.flatnonzero(valid[k, step])) == set(agents), (k, step)
      for i, (x, y, _, v) in agents.items():
        np.testing.assert_allclose(boxes[k, step, i, :2], [x, y], atol=1e-6, err_msg=f"{k} {step}")
        np.testing.assert_allclose(np.hypot(*vel[k, step, i]), v, atol=1e-6)
