"""Reactive IDM traffic (NAVSIM's two-stage `NavsimIDMTrafficAgents`) on hand-built scenes.

Straight road along +x (ego lane y in [-1.75, 1.75] with its baseline at y = 0); the ego starts
at x = 0 with 10 m/s. Vehicles snap to the lane baseline and follow it with IDM.
"""

import numpy as np
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.geometry import box_corners
from drivefuture_jax.metrics.pdm import (
  cache_builder,
  geometry,
  reactive,
  scorer,
  split_scoring,
  toy_scene,
)
from drivefuture_jax.metrics.pdm.simulation import PACIFICA
from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses as cv
from tests.metrics.pdm.reactive_reference import (
  idm_speed,
  sequential_numpy,
  shapely_reference,
)

REACTIVE = scorer.ScorerConfig(traffic="reactive_idm")


def _cache(agents):
  inputs = toy_scene.straight_road_inputs(agents=agents)
  return cache_builder.build_metric_cache(inputs, radius=70.0)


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
  corners = box_corners(*np.moveaxis(boxes, -1, 0))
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
  paths = NavsimPaths.of_world(root)
  split = resolve_split("synthetic_hard_two_stage", paths)
  loader = split.scene_loader(paths, sensors=False)
  preds = {}
  for t in loader.tokens:
    scene = loader.get_scene(t)
    speed = float(np.hypot(*scene.current_frame.ego_velocity))
    preds[t] = cv(speed)
  out = split_scoring.score_predictions(
    split, preds, metric="epdms", output_dir=tmp_path / "a", paths=paths, progress=False
  )
  assert out["traffic"] == "reactive_idm" and out["valid"] == len(loader.tokens)
  assert np.isfinite(out["score"])
  forced = split_scoring.score_predictions(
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
  v_lead = idm_speed(5.0, end - lead_prog, 0.0, length / 2)
  # The follower's own geometry is its snapped box; the leader's is its new projected footprint,
  # whose rear is the leader's box rear after its move (polygon distance along the lane).
  gap_seq = (62.0 - length / 2) - (40.0 - C.dt * 5.0 + length / 2)
  gap_sim = (62.0 - length / 2) - (40.0 + length / 2)
  seq = idm_speed(6.0, gap_seq, v_lead, 0.0)
  sim = idm_speed(6.0, gap_sim, 5.0, 0.0)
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
  box = box_corners(5.0, 1.6, -0.4, PACIFICA.length, PACIFICA.width)
  gap = car.distance(shapely.Polygon(box))
  assert tuple(cache.idm_box[0, 3:]) == (4.5, 2.0)
  expected = idm_speed(4.0, gap, 3.0 * np.cos(-0.4), 0.0)
  assert 3.8 < expected < 4.1  # not clipped, so the gap decides
  np.testing.assert_allclose(np.hypot(*vel[0, 1, 0]), expected, atol=1e-9)
  # Moved off the lane the ego no longer meets the corridor: free road.
  _, free, _ = reactive.simulate(cache, _states(5.0, 6.0, -0.4, 3.0))
  end = cache.idm_path_length[0] - cache.idm_progress[0]
  np.testing.assert_allclose(np.hypot(*free[0, 1, 0]), idm_speed(4.0, end, 0.0, 2.25))
  assert abs(expected - idm_speed(4.0, end, 0.0, 2.25)) > 1e-3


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


def _random_states(rng, r, t=41):
  """(R, T, 11) ego rollouts at constant velocity from random starts near the origin."""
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
  return states


def _curved_lane(rng, spacing=4.0):
  """Circular arc of 100 m through a random point near the origin, a vertex every spacing m."""
  radius = rng.uniform(25, 60) * rng.choice([-1.0, 1.0])
  h0 = rng.uniform(-np.pi, np.pi)
  h = h0 + (np.arange(0.0, 100.0 + spacing / 2, spacing) - 50.0) / radius
  c = rng.uniform(-8, 8, 2)
  x = c[0] + radius * (np.sin(h) - np.sin(h0))
  y = c[1] - radius * (np.cos(h) - np.cos(h0))
  return np.stack([x, y, h], -1)


def _random_cache(rng, curved=False, spacing=4.0):
  """Lanes at random angles through a common region (straight or curved), vehicles on them."""
  lanes = []
  for _ in range(3):
    if curved:
      lanes.append(_curved_lane(rng, spacing))
      continue
    ang = rng.uniform(-np.pi, np.pi)
    c = rng.uniform(-8, 8, 2)
    d = np.array([np.cos(ang), np.sin(ang)])
    a, b = c - 60 * d, c + 60 * d
    lanes.append(np.array([[*a, ang], [*b, ang]]))
  boxes, paths, prog, speed = [], [], [], []
  for k in range(rng.integers(4, 8)):
    lane = lanes[k % 3]
    s = rng.uniform(20, 90)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(lane[:, :2], axis=0).T))])
    pose = [np.interp(s, cum, lane[:, j]) for j in range(3)]
    boxes.append([*pose, rng.uniform(4, 5), rng.uniform(1.8, 2.2)])
    paths.append(lane)
    prog.append(s)
    speed.append(rng.uniform(0, 12))
  return toy_scene.idm_only_cache("random", boxes, paths, prog, speed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simulate_matches_per_rollout_shapely_reference(seed):
  rng = np.random.default_rng(seed)
  cache = _random_cache(rng)
  r = 3
  states = _random_states(rng, r)
  boxes, vel, valid = reactive.simulate(cache, states)
  ref = shapely_reference(cache, states)
  for k in range(r):
    # Step 0 is the logged frame in both.
    for step, agents in enumerate(ref[k][1:], start=1):
      assert set(np.flatnonzero(valid[k, step])) == set(agents), (k, step)
      for i, (x, y, _, v) in agents.items():
        np.testing.assert_allclose(boxes[k, step, i, :2], [x, y], atol=1e-6, err_msg=f"{k} {step}")
        np.testing.assert_allclose(np.hypot(*vel[k, step, i]), v, atol=1e-6)


def _assert_same(got, want):
  for g, w, name in zip(got, want, ("boxes", "velocity", "valid"), strict=True):
    assert g.shape == w.shape and g.dtype == w.dtype, name
    if name == "valid":
      np.testing.assert_array_equal(g, w, err_msg=name)
    else:
      np.testing.assert_allclose(g, w, rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simulate_equals_sequential_numpy_on_random_scenes(seed):
  # The jitted update against the loop-per-vehicle numpy implementation it replaced.
  rng = np.random.default_rng(seed)
  for curved in (False, True):
    cache = _random_cache(rng, curved=curved)
    states = _random_states(rng, 3)
    _assert_same(reactive.simulate(cache, states), sequential_numpy(cache, states))


def test_simulate_equals_references_on_densely_curved_lanes():
  # A vertex every metre, as lane connectors in intersections: about 100 path segments each, so
  # footprints span many segments and the segment-pair pruning decides most tests.
  rng = np.random.default_rng(11)
  cache = _random_cache(rng, curved=True, spacing=1.0)
  cum = np.stack([reactive._arc(p[:, :2]) for p in cache.idm_path])
  assert (reactive._segments(cache.idm_path, cum).count > 60).all()
  states = _random_states(rng, 2)
  got = reactive.simulate(cache, states)
  _assert_same(got, sequential_numpy(cache, states))
  ref = shapely_reference(cache, states[:1])
  for step, agents in enumerate(ref[0][1:], start=1):
    assert set(np.flatnonzero(got[2][0, step])) == set(agents), step
    for i, (x, y, _, v) in agents.items():
      np.testing.assert_allclose(got[0][0, step, i, :2], [x, y], atol=1e-6, err_msg=str(step))
      np.testing.assert_allclose(np.hypot(*got[1][0, step, i]), v, atol=1e-6)


def test_simulate_equals_sequential_numpy_with_parked_and_pedestrians():
  rng = np.random.default_rng(7)
  agents = []
  for i in range(14):
    lane = i % 2
    agents.append(
      dict(
        x=float(rng.uniform(-40, 100)),
        y=0.0 if lane == 0 else 3.5,
        heading=0.0 if lane == 0 else float(np.pi),
        vx=float(rng.uniform(0, 12)) * (1 - 2 * lane),
        track_id=f"t{i}",
        name="vehicle" if i % 5 else "pedestrian",
      )
    )
  # Parked beside the lane, slanted so that passing vehicles touch it (then it is hidden).
  agents.append(dict(x=22.0, y=0.0, vx=8.0, track_id="passing", name="vehicle"))
  agents.append(dict(x=30.0, y=-2.6, heading=0.5, track_id="parked", name="vehicle"))
  agents.append(dict(x=70.0, y=-8.0, track_id="far", name="vehicle"))
  cache = _cache(agents)
  assert cache.idm_parked[-2:].all() and (cache.idm_mode == reactive.MODE_IDM).sum() > 5
  t = np.arange(1, 9) * 0.5
  poses = np.stack([cv(10.0), cv(3.0), np.stack([8 * t, np.minimum(t, 1.0), 0 * t], -1)])
  states = scorer.simulate_poses(cache, poses)
  got = reactive.simulate(cache, states)
  _assert_same(got, sequential_numpy(cache, states))
  assert not got[2][:, 1:, -2].all() and got[2][:, 1:, -1].all()
  _assert_same(reactive.simulate(cache, states[1:2]), sequential_numpy(cache, states[1:2]))


def test_footprint_window_overflow_is_redone(monkeypatch):
  rng = np.random.default_rng(3)
  cache = _random_cache(rng, curved=True)
  states = _random_states(rng, 2)
  want = reactive.simulate(cache, states)
  # Half the bound is too small for the footprints on the 4 m vertex spacing: redone with room.
  bound, run, windows = reactive._window, reactive._rollouts, []

  def rollouts(*args, window, **kw):
    windows.append(window)
    return run(*args, window=window, **kw)

  monkeypatch.setattr(reactive, "_window", lambda seg, reach: max(bound(seg, reach) // 2, 1))
  monkeypatch.setattr(reactive, "_rollouts", rollouts)
  _assert_same(reactive.simulate(cache, states), want)
  assert len(windows) == 2 and windows[1] == 2 * windows[0]
