"""The simulated road users and ego driver: a physically sane ego that keeps off the lane centre
and moves nothing else."""

from __future__ import annotations

import numpy as np

from drivefuture_jax.data.synthetic import traffic
from drivefuture_jax.data.synthetic.world import LOCATIONS, build_world
from tests.data.synthetic.world_files import box_polygon, read_logs


def test_ego_physically_sane(world_root):
  limit = max(e.speed_limit for loc in LOCATIONS for e in build_world(loc, 3).elements.values())
  ego = box_polygon(
    traffic.EGO_REAR_AXLE_TO_CENTER, 0.0, traffic.EGO_LENGTH, traffic.EGO_WIDTH, 0.0
  )
  for name, frames in read_logs(world_root).items():
    speeds = np.array([f["ego_dynamic_state"][0] for f in frames])
    assert np.all(speeds >= 0.0) and np.all(speeds <= limit + 1e-6), name
    xy = np.array([f["ego2global_translation"][:2] for f in frames])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(step <= limit * 0.5 + 0.1), name  # no teleporting between 2 Hz frames
    assert np.all(np.abs([f["ego_dynamic_state"][2] for f in frames]) <= 8.0 + 1e-6)
    for k, f in enumerate(frames):
      for b, n in zip(f["anns"]["gt_boxes"], f["anns"]["gt_names"], strict=True):
        if np.hypot(b[0], b[1]) < 12.0 and n in ("vehicle", "pedestrian"):
          assert not ego.intersects(box_polygon(b[0], b[1], b[3], b[4], b[6])), (name, k, n)


def test_logged_ego_keeps_off_the_lane_centre_and_moves_nothing_else():
  # An ego exactly on its lane centre is collinear, to the last bit, with the agents on its lane
  # (real logs never are); the wobble moves the logged ego pose only, never the traffic.
  wobble = traffic.EgoWobble.draw(np.random.default_rng([3, 0, 3]))
  assert wobble == traffic.EgoWobble.draw(np.random.default_rng([3, 0, 3]))
  world = build_world(LOCATIONS[0], 3)
  base, moved = (
    traffic.simulate(world, np.random.default_rng(5), traffic.HARD, 20, 0.0, w)
    for w in (None, wobble)
  )
  a = np.array([f.ego for f in base.frames])
  b = np.array([f.ego for f in moved.frames])
  lateral = -np.sin(a[:, 2]) * (b[:, 0] - a[:, 0]) + np.cos(a[:, 2]) * (b[:, 1] - a[:, 1])
  along = np.cos(a[:, 2]) * (b[:, 0] - a[:, 0]) + np.sin(a[:, 2]) * (b[:, 1] - a[:, 1])
  np.testing.assert_allclose(along, 0.0, atol=1e-9)
  assert np.all(np.abs(lateral) >= 0.004 - 1e-9) and np.all(np.abs(lateral) <= 0.046 + 1e-9)
  assert len(set(np.sign(lateral))) == 1  # never crosses the centre
  turn = np.arctan2(np.sin(b[:, 2] - a[:, 2]), np.cos(b[:, 2] - a[:, 2]))
  assert 0.0 < np.abs(turn).max() < 0.005
  for f, g in zip(base.frames, moved.frames, strict=True):
    np.testing.assert_array_equal(f.boxes, g.boxes)
    np.testing.assert_array_equal(f.velocities, g.velocities)
    np.testing.assert_array_equal(f.lights, g.lights)
    assert f.ego_element == g.ego_element and abs(f.ego_speed - g.ego_speed) <= 0.01 * f.ego_speed
  # The heading is that of the offset path: along a straight centre, the chord direction.
  s = np.linspace(0.0, 200.0, 2001)
  path = np.array([wobble.shift((x, 0.0, 0.0), 0.0, x)[0] for x in s])
  chord = np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0]))
  np.testing.assert_allclose(chord, 0.5 * (path[1:, 2] + path[:-1, 2]), atol=1e-7)
