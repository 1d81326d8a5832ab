"""Our vector PDM scorer against the per-proposal NAVSIM reference in `navsim_reference.py`.

Every scene is scored by both, proposal by proposal: discrete sub-scores must be equal, EP and
the scores equal to 1e-6, simulated states to 1e-6 relative. Scenes are the hand-built straight
road with agents ahead, behind, oncoming, a static object, red lights, an intersection and a
roadblock connector; proposals are fixed manoeuvres plus seeded random arcs.
"""

import dataclasses
import functools

import numpy as np
import pytest
from shapely.geometry import box

from drivefuture_jax.metrics.pdm import builder, scorer, toy_scene
from drivefuture_jax.metrics.pdm.builder import MapPolygon
from tests.metrics import navsim_reference as ref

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
  return builder.build_metric_cache(inputs, version=version, radius=70.0)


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
