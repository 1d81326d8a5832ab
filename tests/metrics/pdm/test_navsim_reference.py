"""Our vector PDM scorer against the per-proposal NAVSIM reference in `navsim_reference.py`.

Every scene is scored by both, proposal by proposal: discrete sub-scores must be equal, EP and
the scores equal to 1e-6, simulated states to 1e-6 relative. Scenes are the hand-built straight
road with agents ahead, behind, oncoming, a static object, red lights, an intersection and a
roadblock connector; proposals are fixed manoeuvres plus seeded random arcs. Boundary scenes
put proposals just inside and just outside every threshold of NAVSIM's scorer (LK, EP, DDC, TTC,
TLC, NC, comfort, EC) and on both sides of every rule switch, so that a changed constant in
either implementation changes some sub-score.
"""

import dataclasses
import functools

import numpy as np
import pytest
from shapely.geometry import box

from drivefuture_jax.metrics.pdm import cache_builder, scorer, simulation, toy_scene
from drivefuture_jax.metrics.pdm.cache_builder import MapPolygon
from tests.metrics.pdm import navsim_reference as ref

DISCRETE = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "traffic_light_compliance",
  "time_to_collision_within_bound",
  "lane_keeping",
  "history_comfort",
  "comfort",
  "two_frame_extended_comfort",
  "multiplicative_metrics_prod",
)
CONTINUOUS = ("ego_progress", "pdm_score", "score")

STOPPED_CAR = dict(x=25.0, y=0.0, track_id="car", name="vehicle")
CONE = dict(x=20.0, y=0.3, length=0.5, width=0.5, track_id="cone", name="traffic_cone")
ONCOMING = dict(x=60.0, y=3.5, heading=np.pi, vx=-8.0, track_id="onc", name="vehicle")
BEHIND = dict(x=-10.0, y=0.0, vx=12.0, track_id="rear", name="vehicle")
SLOW_AHEAD = dict(x=15.0, y=0.0, vx=4.0, track_id="slow", name="vehicle")
OVERTAKER = dict(x=-14.0, y=3.2, vx=14.0, track_id="overtaker", name="vehicle")
CROSSING = dict(x=9.0, y=-5.0, heading=np.pi / 2, vy=2.0, track_id="cross", name="vehicle")
PEDESTRIAN = dict(x=30.0, y=-3.0, vy=1.5, length=0.6, width=0.6, track_id="ped", name="pedestrian")


def _with_roadblock_connector(inputs):
  # A roadblock connector (with its lane connector) beside the road and outside any
  # intersection: NAVSIM's drivable map keeps only the lane connector, so it is not drivable.
  extra = [
    MapPolygon("rbc", "roadblock_connector", box(-10, -5.25, 100, -1.75)),
    MapPolygon("lc", "lane_connector", box(-10, -5.25, 100, -1.75), roadblock_id="rbc"),
  ]
  return dataclasses.replace(inputs, map_polygons=inputs.map_polygons + extra)


def _standing_when_first_seen(inputs):
  # The crossing car's logged velocity reads 0 in the current frame although it then moves:
  # NAVSIM classifies its collisions with the first object seen (a stopped track), not with
  # the speed at the contact.
  frames = list(inputs.agents)
  frames[inputs.current] = dataclasses.replace(
    frames[inputs.current], velocity=np.zeros_like(frames[inputs.current].velocity)
  )
  return dataclasses.replace(inputs, agents=frames)


SCENES = {
  "clean": dict(),
  "stopped_car_red_light": dict(agents=[STOPPED_CAR], red_light_x=(28, 36)),
  "cone_intersection": dict(agents=[CONE], intersection_x=(30, 50)),
  "oncoming_intersection": dict(agents=[ONCOMING, PEDESTRIAN], intersection_x=(5, 60)),
  "behind_and_slow_ahead": dict(agents=[BEHIND, SLOW_AHEAD, OVERTAKER]),
  # Standing ego queued behind a stopped car: PDM-Closed barely moves, EP is not normalised.
  "queue": dict(speed=0.0, agents=[dict(STOPPED_CAR, x=9.0)]),
  "roadblock_connector": dict(),
  "crossing_first_seen_standing": dict(agents=[CROSSING]),
  # The logged human drives in the oncoming lane next to a stopped car: the filter fires.
  "human_oncoming": dict(
    agents=[STOPPED_CAR],
    human_poses=np.stack([np.arange(1, 11) * 5.0, np.full(10, 3.5), np.zeros(10)], -1),
  ),
  # The logged human stands still: alone it scores full progress, so EP is never filtered.
  "human_stopped": dict(human_poses=np.zeros((10, 3))),
}


@functools.cache
def _cache(name: str, version: str):
  inputs = toy_scene.straight_road_inputs(**SCENES[name])
  if name == "roadblock_connector":
    inputs = _with_roadblock_connector(inputs)
  if name == "crossing_first_seen_standing":
    inputs = _standing_when_first_seen(inputs)
  return cache_builder.build_metric_cache(inputs, version=version, radius=70.0)


def _arc(v: float, yaw_rate: float) -> np.ndarray:
  h = np.cumsum(np.full(8, yaw_rate * 0.5))
  return np.stack([np.cumsum(v * 0.5 * np.cos(h)), np.cumsum(v * 0.5 * np.sin(h)), h], -1)


def proposals(seed: int, n_random: int = 6) -> np.ndarray:
  """(P, 8, 3): straight, stop, brakes, reverse, lane changes, off-road, offsets, creep, arcs."""
  t = np.arange(1, 9) * 0.5
  z = np.zeros(8)
  fixed = [
    toy_scene.constant_velocity_poses(10.0),
    toy_scene.constant_velocity_poses(0.0),
    np.stack([10 * t - 1.5 * np.minimum(t, 10 / 3) ** 2, z, z], -1),
    np.stack([-2 * t, z, z], -1),
    np.stack([10 * t, 3.5 * np.minimum(t, 1.0), z], -1),
    np.stack([10 * t, -3.5 * np.minimum(t / 1.5, 1.0), z], -1),
    np.stack([10 * t, -7.0 * np.minimum(t / 2, 1.0), z], -1),
    np.stack([1.5 * t, 3.5 * np.minimum(t / 2, 1.0), z], -1),
    np.stack([4.0 * t, 3.5 * np.minimum(t / 1.5, 1.0), z], -1),
    np.stack([10 * t, -0.6 * np.minimum(t / 0.5, 1.0), z], -1),
    np.stack([10 * t - 2.25 * np.minimum(t, 10 / 4.5) ** 2, z, z], -1),
    toy_scene.constant_velocity_poses(1.0),
  ]
  rng = np.random.default_rng(seed)
  arcs = [_arc(rng.uniform(0, 15), rng.normal(0, 0.2)) for _ in range(n_random)]
  return np.stack(fixed + arcs)


def assert_same(ours: dict, theirs: list[dict]) -> None:
  """Per proposal: discrete sub-scores equal, EP / scores to 1e-6, states to 1e-6 relative."""
  for p, r in enumerate(theirs):
    np.testing.assert_allclose(
      ours["simulated_states"][p], r["simulated_states"], rtol=1e-6, atol=1e-9
    )
    for name in DISCRETE + CONTINUOUS:
      if name not in r:
        continue
      a, b = float(ours[name][p]), float(r[name])
      if np.isnan(b):
        assert np.isnan(a), (p, name, a)
      elif name in DISCRETE:
        assert a == b, f"proposal {p} {name}: ours {a}, NAVSIM reference {b}"
      else:
        assert a == pytest.approx(b, abs=1e-6), f"proposal {p} {name}: ours {a}, reference {b}"


@pytest.mark.parametrize(
  "version, human_filter", [("v2", "off"), ("v2", "post_fix"), ("v1", "post_fix")]
)
@pytest.mark.parametrize("name", [n for n in SCENES if not n.startswith("human")])
def test_scene_matches_reference(name, version, human_filter):
  # With the filter off every rule shows; the toy human drives through the scene at 10 m/s, so
  # the filter (v2 only) then masks the infractions it shares with the agent.
  c = _cache(name, version)
  poses = proposals(seed=len(name))
  cfg = scorer.ScorerConfig(version=version, human_filter=human_filter)
  ours = scorer.score(c, poses, config=cfg)
  assert_same(ours, ref.score(c, poses, human_filter=human_filter))


# A log timestamp as real ones are (seconds since the epoch need about 0.2 us resolution there):
# NAVSIM then samples the trajectories up to a microsecond off the 0.1 s grid.
LOG_TIMESTAMP_US = 1_630_054_257_283_573


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_navsim_sample_times_match_reference(version):
  inputs = toy_scene.straight_road_inputs(
    **SCENES["behind_and_slow_ahead"], timestamp_us=LOG_TIMESTAMP_US
  )
  c = cache_builder.build_metric_cache(inputs, version=version, radius=70.0)
  poses = proposals(seed=3)
  times = simulation.navsim_sample_times_us(LOG_TIMESTAMP_US, LOG_TIMESTAMP_US + 4_000_000)
  assert (times - LOG_TIMESTAMP_US != np.arange(41) * 100_000).any()  # the scene tests offsets
  cfg = scorer.ScorerConfig(version=version, human_filter="post_fix")
  assert_same(scorer.score(c, poses, config=cfg), ref.score(c, poses, human_filter="post_fix"))


@pytest.mark.parametrize("human_filter", ["post_fix", "pre_fix", "off"])
@pytest.mark.parametrize("name", ["human_oncoming", "human_stopped"])
def test_human_filter_matches_reference(name, human_filter):
  c = _cache(name, "v2")
  poses = proposals(seed=7)
  ours = scorer.score(c, poses, config=scorer.ScorerConfig(human_filter=human_filter))
  assert_same(ours, ref.score(c, poses, human_filter=human_filter))


def test_two_frame_extended_comfort_matches_reference():
  c = _cache("clean", "v2")
  poses = proposals(seed=3)
  # Previous-frame partners: the same plans (EC 1) and unrelated ones (mostly EC 0).
  for prev in (
    scorer.simulate_poses(c, poses),
    scorer.simulate_poses(c, proposals(seed=11)[::-1]),
  ):
    ours = scorer.score(c, poses, prev_states=prev)
    assert_same(ours, ref.score(c, poses, prev_states=prev))


def test_reference_follows_the_rules():
  # The comparisons are only as good as the reference: spot-check it against the rules.
  p = proposals(seed=0)
  names = ("stopped_car_red_light", "roadblock_connector")
  v2 = {n: ref.score(_cache(n, "v2"), p[:7], human_filter="off") for n in names}
  v2["cone_intersection"] = ref.score(_cache("cone_intersection", "v2"), p[:1], human_filter="off")
  col = [r["no_at_fault_collisions"] for r in v2["stopped_car_red_light"]]
  assert col[0] == 0.0 and col[1] == 1.0  # into a stopped car; standing still is not at fault
  assert v2["cone_intersection"][0]["no_at_fault_collisions"] == 0.5  # static object
  assert v2["stopped_car_red_light"][0]["traffic_light_compliance"] == 0.0
  assert v2["stopped_car_red_light"][1]["traffic_light_compliance"] == 1.0
  rbc = v2["roadblock_connector"]
  # Proposal 5 stays inside roadblock and roadblock connector: off-road only because NAVSIM's
  # drivable map holds no roadblock-connector polygons.
  assert rbc[0]["drivable_area_compliance"] == 1.0 and rbc[5]["drivable_area_compliance"] == 0.0
  assert rbc[4]["driving_direction_compliance"] == 0.0  # 10 m/s in the oncoming lane
  assert rbc[4]["lane_keeping"] == 0.0
  assert rbc[1]["history_comfort"] == 0.0  # 10 m/s to a stop in 0.5 s
  assert rbc[0]["score"] == pytest.approx(1.0)


def test_regressions_found_by_the_reference():
  # HC uses v2's 8 / 15 filter windows: braking from 10 m/s to a stop after a steady history is
  # uncomfortable (a window over all 55 states smoothed it away). DAC ignores roadblock
  # connectors and lanes: proposal 5 leaves the roadblock into a connector.
  off = scorer.ScorerConfig(human_filter="off")
  p = proposals(seed=0)
  assert scorer.score(_cache("clean", "v2"), p[1], config=off)["history_comfort"][0] == 0.0
  r = scorer.score(_cache("roadblock_connector", "v2"), p[5], config=off)
  assert r["drivable_area_compliance"][0] == 0.0


# ----------------------------------------------------------------------------------------------
# Rule boundaries: scenes and proposals that sit just inside and just outside every threshold and
# on both sides of every rule switch, so that a changed constant changes some sub-score.


def _shift_ego(inputs, dy: float):
  # The logged ego (and with it the human future) drives dy to the left of the lane centre.
  poses = inputs.ego_poses.copy()
  poses[:, 1] += dy
  return dataclasses.replace(inputs, ego_poses=poses)


def _history(inputs, *, heading=None, lateral_acceleration=None):
  # Replaces the logged headings / lateral accelerations of the 4 frames -1.5 ... 0 s, which
  # HC pads in front of the simulated states.
  poses, acc = inputs.ego_poses.copy(), inputs.ego_acceleration.copy()
  if heading is not None:
    poses[: inputs.current + 1, 2] = heading
  if lateral_acceleration is not None:
    acc[: inputs.current + 1, 1] = lateral_acceleration
  return dataclasses.replace(inputs, ego_poses=poses, ego_acceleration=acc)


def _with_lane_overlap(inputs):
  extra = MapPolygon(
    "lc_over", "lane_connector", box(-10, -1.75, 100, 1.75), roadblock_id="rb_route"
  )
  return dataclasses.replace(inputs, map_polygons=inputs.map_polygons + [extra])


def _profile(accel=0.0, ramp=1.0, until=np.inf, v0=10.0, yaw_rate=0.0, yaw_ramp=1.0):
  """(8, 3) poses of a ramped acceleration (zero after `until`) and yaw rate from speed v0."""
  t = np.arange(1, 81) * 0.05
  a = np.where(t > until, 0.0, accel * np.clip(t / ramp, 0, 1))
  v = np.maximum(v0 + np.cumsum(a) * 0.05, 0.0)
  h = np.cumsum(yaw_rate * np.clip(t / yaw_ramp, 0, 1)) * 0.05
  x, y = np.cumsum(v * np.cos(h)) * 0.05, np.cumsum(v * np.sin(h)) * 0.05
  return np.stack([x, y, h], -1)[9::10]


def _cv(v):
  return toy_scene.constant_velocity_poses(v)


def _creep(v, dy, over):
  t = np.arange(1, 9) * 0.5
  return np.stack([v * t, dy * np.minimum(t / over, 1.0), np.zeros(8)], -1)


# Centre of the ego at 10 m/s: x = 1.461 + step (REAR_AXLE_TO_CENTER = 1.461 m); intersection
# edges half-way between two steps.
_X0 = ref.REAR_AXLE_TO_CENTER
_SIDE_PEDESTRIAN = dict(
  x=2.2, y=-3.0, vy=1.0, length=0.6, width=0.6, track_id="ped", name="pedestrian"
)
_QUEUE_PROPOSALS = [_cv(0.0), _cv(0.5), _cv(1.0), _cv(1.5), _creep(1.2, -8.0, 0.5)]

# name: (scene inputs, versions, human filter, proposals, {(version, metric): reference values}).
BOUNDARY_SCENES = {
  # LK: 0.6 m off the centreline all the way; the intersection skips centre steps 10 ... 30 (21)
  # or 10 ... 31 (22), which neither count nor reset: 20 (fails) or 19 (passes) steps remain.
  "lk_20_steps_around_intersection": (
    lambda: _shift_ego(toy_scene.straight_road_inputs(intersection_x=(_X0 + 9.5, _X0 + 30.5)), 0.6),
    ("v2",),
    "off",
    [_cv(10.0), _cv(9.0)],
    {("v2", "lane_keeping"): [0.0, 1.0]},
  ),
  "lk_19_steps_around_intersection": (
    lambda: _shift_ego(toy_scene.straight_road_inputs(intersection_x=(_X0 + 9.5, _X0 + 31.5)), 0.6),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "lane_keeping"): [1.0]},
  ),
  # EP: a standing ego queued behind a stopped car. PDM-Closed creeps 4.0 m (car at 13 m) or
  # 5.9 m (car at 16 m); proposals creep 0 ... 4.4 m, the last one (3.4 m) off the road.
  "ep_queue_below_5m": (
    lambda: toy_scene.straight_road_inputs(speed=0.0, agents=[dict(STOPPED_CAR, x=13.0)]),
    ("v2", "v1"),
    "off",
    _QUEUE_PROPOSALS,
    {
      ("v2", "ego_progress"): [1.0] * 5,
      ("v1", "ego_progress"): [1.0, 1.0, 1.0, 1.0, 0.0],
    },
  ),
  "ep_queue_above_5m": (
    lambda: toy_scene.straight_road_inputs(speed=0.0, agents=[dict(STOPPED_CAR, x=16.0)]),
    ("v2", "v1"),
    "off",
    _QUEUE_PROPOSALS,
    {},
  ),
  # TTC: a stopped car whose rear (45.5 m) the 0.9 s projection of a 10 m/s ego reaches only
  # from step 33: v1 (steps 0 ... 40) fails, v2 (steps 0 ... 31) passes.
  "ttc_after_step_31": (
    lambda: toy_scene.straight_road_inputs(agents=[dict(STOPPED_CAR, x=47.75)]),
    ("v2", "v1"),
    "off",
    [_cv(10.0), proposals(0)[2]],
    {
      ("v2", "time_to_collision_within_bound"): [1.0, 1.0],
      ("v1", "time_to_collision_within_bound"): [0.0, 1.0],
    },
  ),
  # TTC: an ego creeping at ~1 m/s meets a pedestrian crossing beside its front, first seen
  # by the 0.9 s projection 31-34 deg off the heading: not ahead, so TTC fails only where the
  # rear axle is in an intersection.
  "ttc_pedestrian_beside": (
    lambda: toy_scene.straight_road_inputs(speed=0.0, agents=[_SIDE_PEDESTRIAN]),
    ("v2",),
    "off",
    [_cv(1.0)],
    {("v2", "time_to_collision_within_bound"): [1.0]},
  ),
  "ttc_pedestrian_beside_intersection": (
    lambda: toy_scene.straight_road_inputs(
      speed=0.0, agents=[_SIDE_PEDESTRIAN], intersection_x=(-10.0, 30.0)
    ),
    ("v2",),
    "off",
    [_cv(1.0)],
    {("v2", "time_to_collision_within_bound"): [0.0]},
  ),
  # TTC: 0.2 m in front of a standing ego a stopped car; creeping at 0.3 m/s the projection
  # reaches it, standing (speed < 5e-3 m/s) it is skipped.
  "ttc_creeping_into_queue": (
    lambda: toy_scene.straight_road_inputs(
      speed=0.0, agents=[dict(STOPPED_CAR, x=ref.FRONT_LENGTH + 0.2 + 2.25)]
    ),
    ("v2", "v1"),
    "off",
    [_cv(0.0), _cv(0.3)],
    {("v2", "time_to_collision_within_bound"): [1.0, 0.0]},
  ),
  # DDC: a slow ego in the oncoming lane; the worst 1 s oncoming progress (11 samples) is
  # 2.08 m (10 samples: 1.90 m), 2.63, 5.44, 5.87 (12 samples: 6.40 m).
  "ddc_slow_in_oncoming_lane": (
    lambda: _shift_ego(toy_scene.straight_road_inputs(speed=2.0), 3.5),
    ("v2", "v1"),
    "off",
    [_cv(1.0), _cv(1.6), _cv(2.4), _cv(5.0), _cv(5.4), _cv(6.0)],
    {("v2", "driving_direction_compliance"): [1.0, 0.5, 0.5, 0.5, 0.5, 0.0]},
  ),
  # TLC: the red lane connector ends 8 cm in front of the ego's rear at t = 0 only.
  "tlc_at_t0_only": (
    lambda: toy_scene.straight_road_inputs(red_light_x=(-4.0, -1.05)),
    ("v2",),
    "off",
    [_cv(10.0), _cv(0.0)],
    {("v2", "traffic_light_compliance"): [0.0, 0.0]},
  ),
  # NC: a car alongside in the left lane and one behind it that cuts into the ego lane. Driving
  # straight, the ego is hit from the side inside its lane (not at fault); drifting left it is
  # hit by the cutting car while still in its lane, then meets the side of the car alongside
  # while in two lanes (at fault).
  "nc_lateral_multiple_lanes": (
    lambda: toy_scene.straight_road_inputs(
      agents=[
        dict(x=_X0, y=3.2, vx=10.0, track_id="side", name="vehicle"),
        dict(x=_X0 - 4.6, y=3.2, vx=10.0, vy=-0.5, track_id="cut", name="vehicle"),
      ]
    ),
    ("v2", "v1"),
    "off",
    [_cv(10.0), _creep(10.0, 1.5, 2.0)],
    {
      ("v2", "no_at_fault_collisions"): [1.0, 0.0],
      ("v1", "no_at_fault_collisions"): [1.0, 0.0],
    },
  ),
  # The same straight drive with a lane connector over the ego lane: corners in two lane
  # polygons, but one holds all four, so the ego is not in multiple lanes and the side hit
  # stays not at fault.
  "nc_lateral_overlapping_lanes": (
    lambda: _with_lane_overlap(BOUNDARY_SCENES["nc_lateral_multiple_lanes"][0]()),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "no_at_fault_collisions"): [1.0]},
  ),
  # Comfort thresholds, in pairs 1-3 % inside / outside one bound (under NAVSIM's LQR fit, whose
  # "jerk" penalty acts on the accelerations themselves): lon. acceleration + (v2; v1 and v2),
  # braking over 3 s (v2), 0.5 s (v1) and 2 s (v2), yaw rate (v1, v2).
  "comfort_bounds": (
    lambda: toy_scene.straight_road_inputs(),
    ("v2", "v1"),
    "off",
    [
      _profile(2.40, 1.0),
      _profile(2.46, 1.0),
      _profile(2.46, 1.5),
      _profile(2.52, 1.5),
      _profile(-6.45, 3.0),
      _profile(-6.6, 3.0),
      _profile(-6.4, 0.5),
      _profile(-6.55, 0.5),
      _profile(-4.8, 2.0),
      _profile(-5.0, 2.0),
      _profile(yaw_rate=0.72),
      _profile(yaw_rate=0.75),
      # The 8-sample acceleration filter of v2: a wider pulse fails, a higher short one passes.
      _profile(2.45, 1.0),
      _profile(2.8, 0.3, until=1.5),
    ],
    {
      ("v2", "history_comfort"): [1, 0, 1, 0, 1, 0, 0, 0, 1, 0, 1, 0, 0, 1],
      ("v1", "comfort"): [0, 0, 1, 0, 1, 1, 1, 0, 1, 1, 1, 0, 0, 1],
    },
  ),
  # HC history: logged lateral acceleration (bound 4.89), a lateral-acceleration pulse (jerk
  # magnitude 8.37) and a heading kink (yaw acceleration 1.93), 1-3 % inside / outside.
  "hc_lateral_acceleration_inside": (
    lambda: _history(toy_scene.straight_road_inputs(), lateral_acceleration=4.35),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [1.0]},
  ),
  "hc_lateral_acceleration_outside": (
    lambda: _history(toy_scene.straight_road_inputs(), lateral_acceleration=4.6),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [0.0]},
  ),
  "hc_jerk_inside": (
    lambda: _history(toy_scene.straight_road_inputs(), lateral_acceleration=[0, 2.66, 2.66, 0]),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [1.0]},
  ),
  "hc_jerk_outside": (
    lambda: _history(toy_scene.straight_road_inputs(), lateral_acceleration=[0, 2.72, 2.72, 0]),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [0.0]},
  ),
  "hc_yaw_acceleration_inside": (
    lambda: _history(toy_scene.straight_road_inputs(), heading=[0, 0.165, 0.165, 0]),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [1.0]},
  ),
  "hc_yaw_acceleration_outside": (
    lambda: _history(toy_scene.straight_road_inputs(), heading=[0, 0.172, 0.172, 0]),
    ("v2",),
    "off",
    [_cv(10.0)],
    {("v2", "history_comfort"): [0.0]},
  ),
}


@functools.cache
def _boundary_cache(name: str, version: str):
  return cache_builder.build_metric_cache(BOUNDARY_SCENES[name][0](), version=version, radius=70.0)


@pytest.mark.parametrize(
  "name, version",
  [(n, v) for n, spec in BOUNDARY_SCENES.items() for v in spec[1]],
)
def test_rule_boundaries_match_reference(name, version):
  _, _, human_filter, poses, expected = BOUNDARY_SCENES[name]
  c = _boundary_cache(name, version)
  poses = np.stack(poses)
  theirs = ref.score(c, poses, human_filter=human_filter)
  # The scene must sit where it was built to: on the stated side of each boundary.
  for (v, metric), values in expected.items():
    if v == version:
      assert [r[metric] for r in theirs] == pytest.approx(values), metric
  cfg = scorer.ScorerConfig(version=version, human_filter=human_filter)
  assert_same(scorer.score(c, poses, config=cfg), theirs)


def _previous_frame(states: np.ndarray, channel: int, offset) -> np.ndarray:
  # The frame 0.5 s earlier, equal to the current one on the overlap but for `offset(t)` added
  # to one state channel.
  prev = np.repeat(states[:1], len(states), axis=0)
  prev[5:] = states[:-5]
  prev[:, channel] += offset(np.arange(len(states)) * 0.1 - 0.5)
  return prev


def test_extended_comfort_thresholds_match_reference():
  # Each EC threshold (RMS of acceleration 0.7, jerk 0.5, yaw rate 0.1, yaw acceleration 0.1)
  # with a previous frame 2-3 % inside (EC 1) and outside (EC 0), the other three well inside.
  c = _cache("clean", "v2")
  poses = np.stack([_cv(10.0)] * 9)
  cur = scorer.simulate_poses(c, poses[:1])[0]
  prev = np.stack(
    [
      _previous_frame(cur, 5, lambda t: np.full_like(t, 0.69)),
      _previous_frame(cur, 5, lambda t: np.full_like(t, 0.71)),
      _previous_frame(cur, 5, lambda t: 0.54 * (t - 1.75)),
      _previous_frame(cur, 5, lambda t: 0.565 * (t - 1.75)),
      _previous_frame(cur, 2, lambda t: 0.098 * t),
      _previous_frame(cur, 2, lambda t: 0.102 * t),
      _previous_frame(cur, 2, lambda t: 0.0163 * np.sin(3 * t)),
      _previous_frame(cur, 2, lambda t: 0.0172 * np.sin(3 * t)),
      # A cubic heading offset: the savgol edge fits of NAVSIM's poly order 2 give RMS 0.098,
      # a poly order 3 would give 0.101.
      _previous_frame(cur, 2, lambda t: 0.0162 * (t - 1.75) ** 3),
    ]
  )
  theirs = ref.score(c, poses, human_filter="off", prev_states=prev)
  assert [r["two_frame_extended_comfort"] for r in theirs] == [1, 0] * 4 + [1]
  assert_same(
    scorer.score(c, poses, prev_states=prev, config=scorer.ScorerConfig(human_filter="off")), theirs
  )
