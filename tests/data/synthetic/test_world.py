"""The road network's signals: every light cycles through its colours and the logs follow them."""

from __future__ import annotations

import numpy as np

from drivefuture_jax.data.synthetic.world import GREEN, LOCATIONS, RED, YELLOW, build_world
from tests.data.synthetic.world_files import read_logs


def test_traffic_lights_cycle_and_logs_follow_the_schedule(world_root):
  world = build_world(LOCATIONS[0], 3)
  for plan in world.signals.values():
    for approach in plan.approaches:
      states = {plan.state(approach, t) for t in np.arange(0.0, plan.cycle, 0.5)}
      assert states == {GREEN, YELLOW, RED}
  # Light states recorded in the logs come from the schedule and both colours occur.
  seen = set()
  for frames in read_logs(world_root).values():
    for f in frames:
      seen |= {r for _, r in f["traffic_lights"]}
  assert seen == {True, False}
  # Route connectors with a light change state within one cycle.
  frames = next(iter(read_logs(world_root).values()))
  route_groups = {int(r) for r in frames[0]["roadblock_ids"]}
  for fid, e in world.elements.items():
    if e.has_light and e.group_fid in route_groups:
      cycle = world.signals[e.node].cycle
      assert len({world.light_state(fid, t) for t in np.arange(0, cycle, 0.5)}) == 3
