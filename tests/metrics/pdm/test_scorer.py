"""Hand-built scenes where each PDM sub-metric takes each of its values.

Straight road along +x (ego lane y in [-1.75, 1.75], oncoming lane y in [1.75, 5.25]); the
expected value of every case follows from the rules in NAVSIM's scorer, as noted per test.
"""

import functools

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import cache_builder, scorer, toy_scene
from drivefuture_jax.metrics.pdm.toy_scene import constant_velocity_poses as cv


@functools.cache
def _cache(agents=(), intersection_x=None, red_light_x=None, version="v2", speed=10.0):
  agents = [dict(a) for a in agents]
  inputs = toy_scene.straight_road_inputs(
    agents=agents, intersection_x=intersection_x, red_light_x=red_light_x, speed=speed
  )
  return cache_builder.build_metric_cache(inputs, version=version, radius=70.0)


def _agent(**kw):
  return tuple(sorted(kw.items()))


def _score(cache, poses, **cfg):
  return scorer.score(cache, np.asarray(poses), config=scorer.ScorerConfig(**cfg))


def lane_change_poses(y: float, speed: float) -> np.ndarray:
  """Poses that move to lateral offset y within 1 s and stay there."""
  t = np.arange(1, 9) * 0.5
  return np.stack([speed * t, y * np.minimum(t / 1.0, 1.0), np.zeros(8)], -1)


def test_clean_scene_human_scores_top():
  c = _cache()
  r = _score(c, c.human_future)
  assert r["score"][0] == pytest.approx(1.0)
  assert r["ego_progress"][0] > 0.99


def test_nc_zero_for_stopped_vehicle_ahead():
  # Ego drives into a stopped vehicle: STOPPED_TRACK collision, vehicle class -> 0.
  c = _cache(agents=(_agent(x=20.0, y=0.0, track_id="car", name="vehicle"),))
  r = _score(c, cv(10.0), human_filter="off")
  assert r["no_at_fault_collisions"][0] == 0.0
  assert r["score"][0] == 0.0


def test_nc_half_for_static_object():
  # Same with a traffic cone (not an AGENT_TYPE) -> 0.5.
  c = _cache(
    agents=(_agent(x=20.0, y=0.0, length=0.5, width=0.5, track_id="cone", name="traffic_cone"),)
  )
  r = _score(c, cv(10.0), human_filter="off")
  assert r["no_at_fault_collisions"][0] == 0.5


def test_nc_one_for_rear_end_by_other():
  # A faster car hits ego from behind: relative angle > 150 deg -> ACTIVE_REAR, not at fault.
  c = _cache(agents=(_agent(x=-9.0, y=0.0, vx=14.0, track_id="car", name="vehicle"),))
  r = _score(c, cv(10.0), human_filter="off")
  assert r["no_at_fault_collisions"][0] == 1.0


def test_dac_zero_off_road_and_one_on_road():
  c = _cache()
  r = _score(c, np.stack([lane_change_poses(-4.0, 10.0), cv(10.0)]), human_filter="off")
  np.testing.assert_array_equal(r["drivable_area_compliance"], [0.0, 1.0])


def test_ddc_values_in_oncoming_lane():
  # Centre in the off-route lane: 1 s window progress ~speed -> <2 m: 1, <6 m: 0.5, else 0.
  c = _cache()
  poses = np.stack(
    [lane_change_poses(3.5, 1.0), lane_change_poses(3.5, 4.0), lane_change_poses(3.5, 10.0)]
  )
  r = _score(c, poses, human_filter="off")
  np.testing.assert_array_equal(r["driving_direction_compliance"], [1.0, 0.5, 0.0])


def test_ddc_intersection_exception_v2_only():
  c2 = _cache(intersection_x=(-60.0, 200.0))
  r2 = _score(c2, lane_change_poses(3.5, 10.0)[None], human_filter="off")
  assert r2["driving_direction_compliance"][0] == 1.0
  c1 = _cache(intersection_x=(-60.0, 200.0), version="v1")
  r1 = _score(c1, lane_change_poses(3.5, 10.0)[None], version="v1")
  assert r1["driving_direction_compliance"][0] == 0.0


def test_tlc_red_connector():
  c = _cache(red_light_x=(25.0, 30.0))
  r = _score(c, np.stack([cv(10.0), cv(3.0)]), human_filter="off")
  # 10 m/s reaches x = 25 (front bumper 4.05 m ahead) before 4 s; 3 m/s does not.
  np.testing.assert_array_equal(r["traffic_light_compliance"], [0.0, 1.0])


def test_ttc_zero_when_braking_short_of_stopped_car():
  # Braking from 10 m/s towards a stop at x = 20: the tracked ego (actuator lags) ends at
  # x = 21.76 m, front bumper 25.80 m; a stopped car whose rear is at 26.15 m is not hit, but the
  # 0.9 s constant-velocity projection (about 3 m at 3 s) reaches it; one 10 m further is safe.
  t = np.arange(1, 9) * 0.5
  brake = np.stack([10 * t - 1.25 * t**2, np.zeros(8), np.zeros(8)], -1)
  c = _cache(agents=(_agent(x=28.4, y=0.0, track_id="car", name="vehicle"),))
  r = _score(c, brake[None], human_filter="off")
  assert r["no_at_fault_collisions"][0] == 1.0
  assert r["time_to_collision_within_bound"][0] == 0.0
  r_far = _score(
    _cache(agents=(_agent(x=38.4, y=0.0, track_id="car"),)), brake[None], human_filter="off"
  )
  assert r_far["time_to_collision_within_bound"][0] == 1.0


def test_lane_keeping():
  # 1 m off the centerline for > 2 s -> 0; inside an intersection those steps do not count.
  c = _cache()
  r = _score(c, np.stack([lane_change_poses(1.0, 10.0), cv(10.0)]), human_filter="off")
  np.testing.assert_array_equal(r["lane_keeping"], [0.0, 1.0])
  ci = _cache(intersection_x=(-60.0, 200.0))
  ri = _score(ci, lane_change_poses(1.0, 10.0)[None], human_filter="off")
  assert ri["lane_keeping"][0] == 1.0


def circle_poses(radius: float, speed: float) -> np.ndarray:
  """Poses on a left circle of `radius` driven at `speed` (yaw rate speed / radius)."""
  w = speed / radius
  th = w * np.arange(1, 9) * 0.5
  return np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], -1)


def test_comfort_values():
  # A 6.7 m radius circle at 10 m/s turns at 1.5 rad/s > 0.95 rad/s -> uncomfortable.
  turn = circle_poses(6.67, 10.0)
  c = _cache()
  r = _score(c, np.stack([turn, cv(10.0)]), human_filter="off")
  np.testing.assert_array_equal(r["history_comfort"], [0.0, 1.0])
  c1 = _cache(version="v1")
  r1 = _score(c1, np.stack([turn, cv(10.0)]), version="v1")
  np.testing.assert_array_equal(r1["comfort"], [0.0, 1.0])


def test_ep_strictly_between():
  # Half the reference's speed: the ego slows from 10 m/s towards 5 m/s, so it covers between
  # 20 m and 40 m while PDM-Closed covers 40 m.
  c = _cache()
  r = _score(c, cv(5.0)[None])
  assert 0.5 < r["ego_progress"][0] < 1.0


def test_ec_with_previous_frame():
  c = _cache()
  same = _score(c, cv(10.0)[None])["simulated_states"]
  hard = _score(c, circle_poses(6.67, 10.0)[None])["simulated_states"]
  cfg = scorer.ScorerConfig()
  r_ok = scorer.score(c, cv(10.0)[None], config=cfg, prev_states=same)
  r_bad = scorer.score(c, cv(10.0)[None], config=cfg, prev_states=hard)
  assert r_ok["two_frame_extended_comfort"][0] == 1.0
  assert r_bad["two_frame_extended_comfort"][0] == 0.0
  # EC enters the score with weight 2 of 16.
  assert r_bad["score"][0] == pytest.approx(14.0 / 16.0)


def test_v1_pdms_formula():
  c = _cache(version="v1")
  r = _score(c, cv(5.0)[None], version="v1")
  ep = r["ego_progress"][0]
  expect = (5 * ep + 5 * r["time_to_collision_within_bound"][0] + 2 * r["comfort"][0]) / 12
  assert r["score"][0] == pytest.approx(expect)


def test_human_filter_post_and_pre_fix():
  # The logged human drives into a stopped car (human NC = 0): the agent's NC is set to 1.
  c = _cache(agents=(_agent(x=20.0, y=0.0, track_id="car", name="vehicle"),))
  post = _score(c, cv(10.0)[None], human_filter="post_fix")
  pre = _score(c, cv(10.0)[None], human_filter="pre_fix")
  off = _score(c, cv(10.0)[None], human_filter="off")
  assert off["no_at_fault_collisions"][0] == 0.0
  assert post["no_at_fault_collisions"][0] == 1.0 and pre["no_at_fault_collisions"][0] == 1.0
  assert post["score"][0] > 0.5
  assert pre["score"][0] == 0.0


def test_batched_equals_one_by_one():
  c = _cache(
    agents=(
      _agent(x=20.0, y=0.0, track_id="car", name="vehicle"),
      _agent(x=30.0, y=3.5, vx=-8.0, heading=np.pi, track_id="onc"),
    ),
    red_light_x=(35.0, 40.0),
  )
  rng = np.random.default_rng(0)
  poses = np.stack([lane_change_poses(rng.uniform(-3, 4), rng.uniform(0, 12)) for _ in range(6)])
  cfg = scorer.ScorerConfig(human_filter="off")
  batched = scorer.score(c, poses, config=cfg)
  keys = [
    "score",
    "no_at_fault_collisions",
    "time_to_collision_within_bound",
    "ego_progress",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "lane_keeping",
  ]
  for i in range(len(poses)):
    single = scorer.score(c, poses[i : i + 1], config=cfg)
    for k in keys:
      np.testing.assert_allclose(batched[k][i], single[k][0], err_msg=k)
  c2 = _cache()
  multi = scorer.score_batch([c, c2], [poses[:3], poses[3:]], config=cfg)
  np.testing.assert_allclose(multi[0]["score"], batched["score"][:3])
  np.testing.assert_allclose(multi[1]["score"], scorer.score(c2, poses[3:], config=cfg)["score"])


def test_version_mismatch_names_token():
  with pytest.raises(ValueError, match="0123456789abcdef"):
    _score(_cache(version="v1"), cv(10.0)[None])
