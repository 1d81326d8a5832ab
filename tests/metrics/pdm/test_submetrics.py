"""Sub-scores of the PDM scorer on hand-made inputs, and the collision prefilter against the
dense one it prunes."""

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import geometry, submetrics
from drivefuture_jax.metrics.pdm.simulation import NUM_STATE, PACIFICA, StateIndex


def test_ego_coords_are_the_box_around_the_centre_ahead_of_the_rear_axle():
  state = np.zeros(NUM_STATE)
  state[[StateIndex.X, StateIndex.Y, StateIndex.HEADING]] = (10.0, -2.0, np.pi / 2)
  coords = submetrics.ego_coords(state)
  # Facing +y: the centre is rear_axle_to_center ahead, "left" is -x.
  cx, cy = 10.0, -2.0 + PACIFICA.rear_axle_to_center
  half_l, half_w = PACIFICA.length / 2, PACIFICA.width / 2
  want = [
    (cx - half_w, cy + half_l),  # front-left
    (cx - half_w, cy - half_l),  # rear-left
    (cx + half_w, cy - half_l),  # rear-right
    (cx + half_w, cy + half_l),  # front-right
    (cx, cy),
  ]
  np.testing.assert_allclose(coords, want, atol=1e-12)


def test_first_seen_speed_is_the_speed_of_the_first_present_step():
  velocity = np.zeros((3, 3, 2))
  velocity[:, 0] = [[3.0, 4.0], [0.0, 0.0], [0.0, 0.0]]  # seen moving, then stopped
  velocity[:, 1] = [[9.0, 9.0], [0.0, 0.0], [0.0, 2.0]]  # first seen at step 2
  velocity[:, 2] = 7.0  # never seen
  valid = np.array([[True, False, False], [True, False, False], [True, True, False]])
  np.testing.assert_allclose(submetrics.first_seen_speed(velocity, valid), [5.0, 2.0, 0.0])


def _moving_centres(step_m: np.ndarray, t: int = 41) -> np.ndarray:
  """(P, T, 5, 2) coords whose centre advances `step_m[p]` metres a step along x."""
  x = step_m[:, None] * np.arange(t)[None]
  coords = np.zeros((len(step_m), t, 5, 2))
  coords[:, :, 4, 0] = x
  return coords


def test_driving_direction_counts_oncoming_metres_within_any_second():
  # Oncoming over every step: a 1 s window (11 states, 10 steps) holds 10 steps of progress.
  coords = _moving_centres(np.array([0.15, 0.5, 0.7]))
  areas = {
    "oncoming_traffic": np.ones((3, 41), dtype=bool),
    "intersection": np.zeros((3, 41), dtype=bool),
  }
  got = submetrics.driving_direction_compliance(coords, areas, intersection_exception=True)
  np.testing.assert_array_equal(got, [1.0, 0.5, 0.0])  # 1.5 m < 2, 5 m < 6, 7 m >= 6
  # Inside an intersection v2 excuses the oncoming lane, v1 does not.
  areas["intersection"][:] = True
  v2 = submetrics.driving_direction_compliance(coords, areas, intersection_exception=True)
  v1 = submetrics.driving_direction_compliance(coords, areas, intersection_exception=False)
  np.testing.assert_array_equal(v2, [1.0, 1.0, 1.0])
  np.testing.assert_array_equal(v1, [1.0, 0.5, 0.0])


def test_lane_keeping_fails_after_the_window_of_consecutive_off_centre_steps():
  dist = np.zeros((5, 41))
  dist[0, 5:24] = 1.0  # 19 steps off-centre: kept
  dist[1, 5:25] = 1.0  # 20 steps: fails
  dist[2, 5:15] = dist[2, 16:26] = 1.0  # 10 + 10, interrupted by a step on the centre: kept
  dist[3, 5:25] = 1.0  # 20 steps, one in an intersection (not counted): 19, kept
  dist[4, 5:26] = 1.0  # 21 steps, one in an intersection (no reset either): 20, fails
  intersection = np.zeros((5, 41), dtype=bool)
  intersection[3:, 14] = True
  got = submetrics.lane_keeping(None, {"intersection": intersection}, None, dist=dist)
  np.testing.assert_array_equal(got, [1.0, 0.0, 1.0, 1.0, 0.0])
  assert submetrics.drivable_area_compliance(
    {"non_drivable_area": np.array([[False, False], [False, True]])}
  ).tolist() == [1.0, 0.0]


def _dense_contacts(ego, agents, origin, vehicle=PACIFICA):
  """The collision prefilter without the (step, agent) pruning: every triple in float32."""
  _, p, n = ego.shape
  a = agents.shape[-1]
  ex = (ego[0].T - origin[0]).astype(np.float32)[:, None, :]
  ey = (ego[1].T - origin[1]).astype(np.float32)[:, None, :]
  qx = (agents[0] - origin[0]).astype(np.float32)[:, :, None]
  qy = (agents[1] - origin[1]).astype(np.float32)[:, :, None]
  reach = (agents[2] + (0.5 * np.hypot(vehicle.length, vehicle.width) + 1e-2)) ** 2
  d2 = (ex - qx) ** 2 + (ey - qy) ** 2
  flat = np.flatnonzero(d2 <= reach.astype(np.float32)[:, :, None])
  fa, ip = np.divmod(flat, p)
  it = fa // a
  ia = fa - it * a
  e = ego[:, ip, it]
  q = agents[:, it, ia]
  hit = geometry.oriented_boxes_intersect(
    q[0] - e[0], q[1] - e[1], e[2], e[3], vehicle.length / 2, vehicle.width / 2, *q[3:]
  )
  return ip[hit], it[hit], ia[hit]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_contacts_equal_dense_prefilter(seed):
  rng = np.random.default_rng(seed)
  p, s, a = 37, 23, 19
  origin = rng.uniform(-1e5, 1e5, 2)
  heading = rng.uniform(-np.pi, np.pi, (p, s))
  ego = np.stack(
    [
      origin[0] + rng.uniform(-30, 30, (p, s)),
      origin[1] + rng.uniform(-10, 10, (p, s)),
      np.cos(heading),
      np.sin(heading),
    ]
  )
  ego[0, rng.random((p, s)) < 0.2] = np.nan  # steps not to test
  ego[0, :, 3] = np.nan  # a step without any centre
  boxes = np.concatenate(
    [
      origin + rng.uniform(-40, 40, (s, a, 2)),
      rng.uniform(-np.pi, np.pi, (s, a, 1)),
      rng.uniform(0.5, 12, (s, a, 2)),
    ],
    -1,
  )
  valid = rng.random((s, a)) < 0.8
  agents = submetrics._agent_pack(boxes, valid)
  got = submetrics._box_contacts(ego, agents, origin)
  expect = _dense_contacts(ego, agents, origin)
  assert len(expect[0]) > 0
  for g, e in zip(got, expect, strict=True):
    np.testing.assert_array_equal(g, e)
