"""The metric cache's 10 Hz observation against NAVSIM's `_interpolate_gt_observation` rules.

Each case is worked out by hand from NAVSIM's `StateInterpolator` (linear over the frames a
track is seen in, headings unwrapped, present where `start <= t <= end` in float arithmetic)
and from which tracks its scorers and PDM-Closed drop at t = 0.
"""

import dataclasses

import numpy as np
import pytest

from drivefuture_jax.metrics.pdm import cache_builder, toy_scene
from drivefuture_jax.metrics.pdm.cache_builder import AgentFrame


def _frames(tracks: dict, num_frames: int) -> list[AgentFrame]:
  """tracks: id -> (name, {frame index: (x, y, heading, vx)})."""
  out = []
  for i in range(num_frames):
    rows = [(tid, name, s[i]) for tid, (name, s) in tracks.items() if i in s]
    out.append(
      AgentFrame(
        boxes=np.array([[x, y, h, 4.0, 2.0] for _, _, (x, y, h, _) in rows]).reshape(-1, 5),
        velocity=np.array([[vx, 0.0] for _, _, (_, _, _, vx) in rows]).reshape(-1, 2),
        track_ids=np.array([tid for tid, _, _ in rows], dtype=str),
        names=np.array([name for _, name, _ in rows], dtype=str),
      )
    )
  return out


def test_gaps_are_interpolated_and_float_boundaries_follow_navsim():
  frames = _frames(
    {
      # Seen at 0, 0.5 and 1.5 s (missing at 1.0 s): interpolated across the gap.
      "gap": ("vehicle", {0: (0.0, 0, 0, 2.0), 1: (1.0, 0, 0, 2.0), 3: (3.0, 0, 0, 2.0)}),
      # Last seen at 1.0 s: present up to step 10, not after.
      "to1": ("vehicle", {0: (0.0, 5, 0, 0.0), 1: (0.0, 5, 0, 0.0), 2: (0.0, 5, 0, 0.0)}),
      # Heading wraps from 3.1 to -3.1 rad: it turns by 0.083 rad, not by 6.2.
      "wrap": ("vehicle", {0: (0.0, 9, 3.1, 0.0), 1: (0.0, 9, -3.1, 0.0)}),
    },
    num_frames=9,
  )
  boxes, vel, valid, _, ids = cache_builder.interpolate_agents(frames, 41)
  gap, to1, wrap = (list(ids).index(k) for k in ("gap", "to1", "wrap"))
  assert valid[:16, gap].all() and not valid[16:, gap].any()
  np.testing.assert_allclose(boxes[12, gap, 0], 2.4)  # between 1.0 m at 0.5 s and 3.0 m at 1.5 s
  assert valid[:11, to1].all() and not valid[11:, to1].any()
  step = np.angle(np.exp(1j * (boxes[1:6, wrap, 2] - boxes[:5, wrap, 2])))
  np.testing.assert_allclose(step, (2 * np.pi - 6.2) / 5, atol=1e-12)


def test_interpolation_of_all_tracks_at_once_is_numpys_bit_for_bit():
  # NAVSIM interpolates each track with numpy; ours interpolates a sighting pattern at once.
  rng = np.random.default_rng(1)
  for _ in range(100):
    xp = np.sort(rng.choice(np.arange(0, 5, 0.5), rng.integers(2, 8), replace=False))
    x = np.concatenate([np.arange(0, 5, 0.1), xp, [-1.0, 9.0]])
    fp = rng.normal(size=(len(xp), 4, 3)) * rng.choice([1e-3, 1.0, 1e5])
    got = cache_builder.interp_columns(x, xp, fp)
    for a in range(4):
      for c in range(3):
        np.testing.assert_array_equal(got[:, a, c], np.interp(x, xp, fp[:, a, c]))


@pytest.mark.parametrize("name", ["vehicle", "traffic_cone"])
def test_a_track_seen_once_is_repeated_at_every_step(name):
  # Seen only at 2.0 s, with a logged speed: NAVSIM repeats that object from t = 0 on.
  frames = _frames({"once": (name, {4: (20.0, 1.0, 0.2, 3.0)})}, num_frames=11)
  boxes, vel, valid, _, _ = cache_builder.interpolate_agents(frames, 41)
  assert valid[:, 0].all()
  np.testing.assert_allclose(boxes[:, 0], np.tile([20.0, 1.0, 0.2, 4.0, 2.0], (41, 1)))
  np.testing.assert_allclose(vel[:, 0, 0], 3.0 if name == "vehicle" else 0.0)


def test_frames_beyond_the_horizon_are_not_read():
  # Seen at 4.0 s and 4.5 s: the 4 s observation reads one sighting (repeated everywhere), the
  # 5 s one interpolates from 4.0 s on.
  frames = _frames(
    {"late": ("vehicle", {8: (10.0, 0, 0, 2.0), 9: (11.0, 0, 0, 2.0)})}, num_frames=11
  )
  _, _, valid, _, _ = cache_builder.interpolate_agents(frames, 41)
  assert valid[:, 0].all()
  _, _, valid, _, _ = cache_builder.interpolate_agents(frames, 51)
  assert not valid[:40, 0].any() and valid[40:46, 0].all() and not valid[46:, 0].any()


def test_agents_overlapping_the_ego_at_t0_are_dropped_in_v2_only():
  inputs = toy_scene.straight_road_inputs(
    agents=[dict(x=1.0, y=0.5, track_id="overlap", name="vehicle")]
  )
  v1 = cache_builder.build_metric_cache(inputs, version="v1", radius=70.0)
  v2 = cache_builder.build_metric_cache(inputs, version="v2", radius=70.0)
  assert v1.agent_valid[:, 0].all() and not v2.agent_valid[:, 0].any()
  assert v1.agent_valid_raw[:, 0].all() and v2.agent_valid_raw[:, 0].all()


def test_pdm_closed_and_reactive_traffic_start_from_the_current_frame():
  # A parked car seen only at 3 s would be repeated from t = 0 in the observation,
  # but neither PDM-Closed nor the reactive traffic sees it at t = 0.
  base = toy_scene.straight_road_inputs()
  late = toy_scene.straight_road_inputs(agents=[dict(x=12.0, y=0.0, track_id="late")])
  frames = list(base.agents)
  frames[base.current + 6] = late.agents[base.current + 6]  # seen at 3 s only
  inputs = dataclasses.replace(base, agents=frames)
  cache = cache_builder.build_metric_cache(inputs, version="v2", radius=70.0)
  clean = cache_builder.build_metric_cache(base, version="v2", radius=70.0)
  assert cache.agent_valid[:, 0].all()
  np.testing.assert_allclose(cache.pdm_closed_poses, clean.pdm_closed_poses)
  assert cache.idm_mode[0] != 1  # not snapped as an IDM vehicle
