"""Human violations: logs in which the recorded human breaks one rule of the PDM score.

Real drivers break the rules now and then, and NAVSIM's human filter (v2) exists for exactly those
tokens: where the logged human fails a sub-score, a planner is not penalised on it. A world whose
human never fails one tests none of that. Each family here stages one kind of violation, as often
as its log has room for (every `SPACING_S` seconds or so):

- `red_light_run` (TLC): the ego drives through its light 0.3 to 1.5 s after it turned red.
- `oncoming_pass` (DDC): the ego passes a car stopped in its lane through the oncoming lane.
- `edge_clip` (DAC): the ego cuts so close to the road edge that its right corners leave it.
- `tailgate` (TTC): the ego follows a stop-and-go lead with a short headway and brakes late.
- `contact` (NC): the ego scrapes a car parked half on the kerb, 0.3 to 0.45 m into its lane.
- `lane_wander` (LK): the ego drifts 0.7 to 0.85 m off its lane centre for 3 to 4 s.

`scenarios.parse_scenarios("human_violations")` is all six. They are scenario families like the
others: a family draws from its own random streams (the default world's bytes stay the same), the
generator simulates a staging and keeps it only if `check` finds the violation in the logged ego
poses (the recorded human trajectory: swerves move the logged pose, see `traffic.EgoSwerve`) and
nothing else went wrong, and `scenario_labels.json` lists the tokens whose 4 s future holds a
violation. Which PDM sub-score each family breaks is `RULES`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic import traffic
from drivefuture_jax.data.synthetic.world import RED, YELLOW_S, World

GROUP = "human_violations"
VIOLATIONS = ("red_light_run", "oncoming_pass", "edge_clip", "tailgate", "contact", "lane_wander")
RULES = {
  "red_light_run": "traffic_light_compliance",
  "oncoming_pass": "driving_direction_compliance",
  "edge_clip": "drivable_area_compliance",
  "tailgate": "time_to_collision_within_bound",
  "contact": "no_at_fault_collisions",
  "lane_wander": "lane_keeping",
}
"""The PDM sub-score (NAVSIM column) each family's human fails."""
SPACING_S = 5.0  # seconds between two violations of one log (a token's future holds one)
DRY_RUNS = 3  # world clocks tried per draw (red lights on the way decide how far the ego gets)
DRY_TRAFFIC = traffic.TrafficConfig(
  spawn_gap=(1e9, 1e9), lead_car_prob=0.0, crossers_per_crosswalk=0, walkers=0, parked_fraction=0.0
)
"""Traffic of a dry run: one car a lane, no pedestrians (the ego's surroundings are cleared)."""
END_MARGIN_M = 8.0  # a violation stays this far from the ends of its lane (intersections)
FIRST_TOKEN = 3
FUTURE_FRAMES = 8
EGO_FRONT = traffic.EGO_REAR_AXLE_TO_CENTER + traffic.EGO_LENGTH / 2.0
EGO_REAR = traffic.EGO_LENGTH / 2.0 - traffic.EGO_REAR_AXLE_TO_CENTER
EGO_HALF_WIDTH = traffic.EGO_WIDTH / 2.0
FRAME_S = traffic.DT * traffic.STEPS_PER_FRAME


# ---------------------------------------------------------------------------------------------
# The ego's route as one arc-length coordinate


class _Route:
  """Element fids of a route and the arc length at which each starts."""

  def __init__(self, world: World, route: tuple):
    self.world, self.route = world, tuple(route)
    lengths = [world.elements[f].length for f in self.route]
    self.starts = np.concatenate([[0.0], np.cumsum(lengths)])

  def locate(self, r: float) -> tuple[int, float]:
    """(index into the route, arc length on that element) of route coordinate r."""
    j = int(np.clip(np.searchsorted(self.starts, r, side="right") - 1, 0, len(self.route) - 1))
    return j, r - float(self.starts[j])

  def pose(self, r: float, lateral: float = 0.0) -> tuple[float, float, float]:
    """(x, y, yaw) at route coordinate r, `lateral` metres left of the centre line."""
    j, s = self.locate(r)
    e = self.world.elements[self.route[j]]
    x, y, yaw = geo.pose_at(e.centerline, e.cum, s)
    return x - np.sin(yaw) * lateral, y + np.cos(yaw) * lateral, yaw


def _extend(world: World, rng: np.random.Generator, route: list, length_m: float, prefer=None):
  """The route continued at random to `length_m`, through connectors whose lane `prefer`s (if
  one does)."""
  route = list(route)
  total = sum(world.elements[f].length for f in route)
  while total < length_m:
    nxt = list(world.successors[route[-1]])
    if prefer is not None and not world.elements[route[-1]].is_connector:
      liked = [c for c in nxt if all(prefer(f) for f in world.successors[c])]
      straight = [c for c in liked or nxt if world.elements[c].turn == "straight"]
      nxt = straight or liked or nxt
    route.append(int(nxt[int(rng.integers(len(nxt)))]))
    total += world.elements[route[-1]].length
  return tuple(route)


def _lanes(world: World) -> list:
  return [e for _, e in sorted(world.elements.items()) if not e.is_connector]


def _outermost(world: World, fid: int) -> bool:
  return world.group_lanes[world.elements[fid].group_fid][-1] == fid


def _innermost(world: World, fid: int) -> bool:
  return world.group_lanes[world.elements[fid].group_fid][0] == fid


def _crosswalk_stretches(world: World, fid: int) -> list:
  """(s0, s1) stretches of a lane at its crosswalks, with 8 m margins (no staged car there)."""
  return [(cw.lanes[fid][0] - 8.0, cw.lanes[fid][1] + 8.0) for cw in world.crosswalks
          if fid in cw.lanes]  # fmt: skip


def _cone_stretches(world: World, fid: int) -> list:
  """(s0, s1) stretches of a lane beside its traffic cones, with 15 m margins."""
  e = world.elements[fid]
  out = []
  line = shapely.LineString(e.centerline)
  for x, y, _ in np.asarray(world.cone_spots).reshape(-1, 3):
    p = shapely.Point(x, y)
    if line.distance(p) < e.width / 2.0 + 3.0:
      s = float(line.project(p))
      out.append((s - 15.0, s + 15.0))
  return out


def spots(
  route: _Route,
  r_from: float,
  r_to: float,
  before: float,
  after: float,
  lane_ok,
  spacing: float,
  car: tuple | None = None,
) -> list[float]:
  """Route coordinates of the violations of a log, in order.

  A spot r is where a violation's key moment is; [r - before, r + after] must lie on one lane
  (not a connector) for which `lane_ok(fid)` holds, END_MARGIN_M from its ends and clear of its
  cones, and a staged car at [r + car[0], r + car[1]] clear of its crosswalks (whose crossers
  the staging removes).

  Args:
    route: the ego's route.
    r_from: the earliest spot.
    r_to: the latest spot.
    before: metres the violation needs before its spot.
    after: metres it needs after it.
    lane_ok: which lanes may hold one.
    spacing: least distance between two spots.
    car: where a staged car stands relative to the spot, or None.

  Returns:
    The spots (possibly none).
  """
  out: list[float] = []
  r = r_from
  for j, fid in enumerate(route.route):
    e = route.world.elements[fid]
    if e.is_connector or not lane_ok(fid):
      continue
    lo = float(route.starts[j]) + END_MARGIN_M + before
    hi = float(route.starts[j]) + e.length - END_MARGIN_M - after
    base = float(route.starts[j])
    cones = [(base + a, base + b) for a, b in _cone_stretches(route.world, fid)]
    walks = [(base + a, base + b) for a, b in _crosswalk_stretches(route.world, fid)]
    while True:
      r = max(r, lo)
      if r > hi or r > r_to:
        break
      hit = [b + before for a, b in cones if a < r + after and b > r - before]
      if car is not None:
        hit += [b - car[0] for a, b in walks if a < r + car[1] and b > r + car[0]]
      if hit:
        r = max(hit) + 1e-6
        continue
      out.append(r)
      r += spacing
    if r > r_to:
      break
  return out


# ---------------------------------------------------------------------------------------------
# Staging


def _start(world: World, rng: np.random.Generator, lane_ok, before: float, after: float,
           t_event: float, speed=(0.65, 0.85)) -> tuple | None:  # fmt: skip
  """Where the ego starts so that it reaches a first violation spot at about t_event.

  The spot is drawn on a lane for which `lane_ok` holds and that has room for the violation
  (`before` and `after` metres around it); the ego starts on that lane, or on a lane leading
  into it when the spot is too close to the lane's start.

  Returns:
    (spot lane, start arc length s0, speed, speed factor, route, spot's route coordinate), or
    None if the draw does not fit.
  """
  room = 2.0 * END_MARGIN_M + before + after
  lanes = [e for e in _lanes(world) if lane_ok(e.fid) and e.length > room]
  if not lanes:
    return None
  a = lanes[int(rng.integers(len(lanes)))]
  r = float(rng.uniform(END_MARGIN_M + before, a.length - END_MARGIN_M - after))
  v = float(rng.uniform(*speed)) * a.speed_limit
  factor = min(0.95, v / a.speed_limit)
  route, s0 = [a.fid], r - v * t_event
  while s0 < 3.0:  # start on the lanes before, through straight connectors where there are
    connectors = list(world.predecessors[route[0]])
    if not connectors:
      return None
    straight = [c for c in connectors if world.elements[c].turn == "straight"]
    c = world.elements[(straight or connectors)[int(rng.integers(len(straight or connectors)))]]
    p = world.elements[world.predecessors[c.fid][0]]
    route = [p.fid, c.fid, *route]
    s0 += p.length + c.length
    r += p.length + c.length
  first = world.elements[route[0]]
  if s0 >= first.length:  # it starts on the connector after that lane, if no light guards it
    route, s0, r = route[1:], s0 - first.length, r - first.length
    if world.elements[route[0]].has_light:
      return None
  return a, s0, v, factor, _extend(world, rng, route, 900.0, lane_ok), r


class _Drive:
  """How the ego drives its route when nothing is staged on it: a dry run of the simulation.

  Statics and swerves do not change how the simulated ego drives (the IDM does not see parked
  objects; a swerve moves only the logged pose), so where the ego is at each frame of the dry
  run is where it will be, up to the random traffic that enters its cleared surroundings
  (`check` catches that).
  """

  def __init__(self, world, rng, ego, clear, crosswalks, num_frames, time_offset):
    trace = traffic.simulate(
      world,
      np.random.default_rng(int(rng.integers(2**32))),
      DRY_TRAFFIC,
      num_frames,
      time_offset,
      None,
      traffic.Staging(ego=ego, clear_elements=clear, clear_crosswalks=crosswalks),
    )
    self.s0 = ego.s
    self.odometer = np.maximum.accumulate([f.ego_odometer for f in trace.frames])
    self.speed = np.array([f.ego_speed for f in trace.frames])
    self.times = np.arange(len(trace.frames)) * FRAME_S

  def time_at(self, r: float) -> float:
    """When the rear axle reaches route coordinate r (inf if it never does)."""
    d = r - self.s0
    if d > self.odometer[-1]:
      return float("inf")
    return float(self.times[int(np.searchsorted(self.odometer, d))])

  def slowest(self, r0: float, r1: float) -> float:
    """The lowest speed between route coordinates r0 and r1 in the log (0 if it never gets to
    r0)."""
    t0, t1 = self.time_at(r0), self.time_at(r1)
    if not np.isfinite(t0):
      return 0.0
    return float(self.speed[(self.times >= t0) & (self.times <= t1)].min())

  def keep(self, where, before, after, min_speed, duration) -> list:
    """The spots reached at min_speed or more, SPACING_S apart in time, inside the log."""
    out, last = [], -np.inf
    for r in where:
      t = self.time_at(r - before)
      if t > duration - 1.0 or t - last < SPACING_S - 0.5:
        continue
      if self.slowest(r - before, r + after) < min_speed:
        continue
      out.append(r)
      last = t
    return out


def _route_lanes(world: World, route: tuple, reach: float) -> list:
  r, out = 0.0, []
  for f in route:
    if r > reach:
      break
    if not world.elements[f].is_connector:
      out.append(f)
    r += world.elements[f].length
  return out


def _plan(world, rng, lane_ok, before, after, t_event, num_frames, speed=(0.65, 0.85),
          spacing_m=0.0, min_speed=2.0, car=None):  # fmt: skip
  """Starts the ego, dry-runs its drive and finds its violation spots.

  Returns:
    (spot lane, ego StagedVehicle without swerves, route, spots, clear set, crosswalks, time
    offset), or None if the draw does not fit.
  """
  duration = (num_frames - 1) * FRAME_S
  start = _start(world, rng, lane_ok, before, after, t_event, speed)
  if start is None:
    return None
  a, s0, v, factor, route_fids, r_first = start
  route = _Route(world, route_fids)
  lanes = _route_lanes(world, route_fids, s0 + 14.0 * duration + 60.0)
  clear = _clear_around(world, lanes)
  crosswalks = _crosswalks_on(world, lanes)
  ego = traffic.StagedVehicle(route_fids, s0, v, factor)
  # As many as a drive at constant speed would find: the most a world clock can give.
  most = len(
    spots(route, r_first - 1.0, s0 + v * duration, before, after, lane_ok, v * SPACING_S, car)
  )
  if not most:
    return None
  best = None
  for _ in range(DRY_RUNS):  # the world clock (lights) that lets the ego make the most of it
    time_offset = float(rng.uniform(0.0, 600.0))
    drive = _Drive(world, rng, ego, clear, crosswalks, num_frames, time_offset)
    r_to = s0 + drive.odometer[-1]
    where = spots(route, r_first - 1.0, r_to, before, after, lane_ok, spacing_m or v * 2.0, car)
    where = drive.keep(where, before, after, min_speed, duration)
    if not where or drive.time_at(where[0] - before) > t_event + 1.0:
      continue
    if best is None or len(where) > len(best[0]):
      best = where, time_offset
    if len(where) >= most:
      break
  if best is None:
    return None
  return a, ego, route, best[0], clear, crosswalks, best[1]


def _clear_around(world: World, lanes) -> frozenset:
  """The lanes, their lane groups, the connectors in and out and the lanes those come from."""
  out = set()
  for f in lanes:
    out |= set(world.group_lanes[world.elements[f].group_fid])
  for f in list(out):
    for c in world.predecessors[f]:
      out.add(c)
      out |= set(world.predecessors[c])
    out |= set(world.successors[f])
  return frozenset(out)


def _car(rng: np.random.Generator) -> tuple:
  return float(rng.uniform(4.3, 5.2)), float(rng.uniform(1.8, 1.95)), float(rng.uniform(1.45, 1.8))


def _static_car(route: _Route, centre: float, lateral: float, dims) -> tuple:
  x, y, yaw = route.pose(centre, lateral)
  return ("vehicle", float(x), float(y), float(yaw), *dims)


def _contact(world, rng, t_event, num_frames):
  outer = lambda f: _outermost(world, f)  # noqa: E731
  cars = [_car(rng) for _ in range(6)]
  after = EGO_FRONT + max(c[0] for c in cars) + 2.0
  plan = _plan(world, rng, outer, 0.0, after, t_event, num_frames, min_speed=2.0,
               car=(EGO_FRONT - 1.0, after))  # fmt: skip
  if plan is None:
    return None
  a, ego, route, where, clear, crosswalks, time_offset = plan
  statics, overlaps = [], []
  for r, dims in zip(where, cars, strict=False):
    overlap = float(rng.uniform(0.3, 0.45))
    lateral = -(EGO_HALF_WIDTH - overlap + dims[1] / 2.0)
    statics.append(_static_car(route, r + EGO_FRONT + dims[0] / 2.0, lateral, dims))
    overlaps.append(round(overlap, 3))
  staging = traffic.Staging(
    ego=ego, statics=tuple(statics), clear_elements=clear, clear_crosswalks=crosswalks
  )
  return staging, {"lane": a.fid, "overlaps_m": overlaps, "time_offset_s": time_offset}


def _oncoming_lane(world: World, fid: int, s: float) -> int | None:
  """The lane of the other direction beside a lane's left edge at arc length s."""
  e = world.elements[fid]
  x, y, yaw = geo.pose_at(e.centerline, e.cum, s)
  p = shapely.Point(x - np.sin(yaw) * e.width, y + np.cos(yaw) * e.width)
  for other in _lanes(world):
    if other.group_fid == e.group_fid:
      continue
    line = shapely.LineString(other.centerline)
    if line.distance(p) < 0.3:
      _, _, oyaw = geo.pose_at(other.centerline, other.cum, float(line.project(p)))
      if np.cos(oyaw - yaw) < -0.9:
        return other.fid
  return None


def _oncoming_pass(world, rng, t_event, num_frames):
  single = {e.fid for e in _lanes(world) if len(world.group_lanes[e.group_fid]) == 1}
  if single and rng.uniform() < 0.7:
    inner = lambda f: f in single  # noqa: E731
  else:
    inner = lambda f: _innermost(world, f)  # noqa: E731
  dims = _car(rng)
  ramp = float(rng.uniform(18.0, 24.0))
  # Fully over from 3 m before the stopped car until the ego's rear is 3 m past it.
  hold = EGO_FRONT + 3.0 + dims[0] + 3.0 + EGO_REAR
  before, after = ramp / 2.0, ramp / 2.0 + hold + ramp
  car = (ramp / 2.0 + EGO_FRONT + 2.0, ramp / 2.0 + EGO_FRONT + 4.0 + dims[0])
  plan = _plan(world, rng, inner, before, after, t_event, num_frames, speed=(0.72, 0.88),
               spacing_m=after + before, min_speed=6.5, car=car)  # fmt: skip
  if plan is None:
    return None
  a, ego, route, where, clear, crosswalks, time_offset = plan
  where = [r for r in where if _oncoming_lane(world, *_on(route, r)) is not None]
  if not where:
    return None
  swerves, statics, oncoming = [], [], set()
  for r in where:
    fid, s = _on(route, r)
    begin = r - ramp / 2.0  # the centre crosses the lane line half-way through the ramp
    swerves.append(traffic.EgoSwerve(begin - ego.s, ramp, hold, ramp, world.elements[fid].width))
    statics.append(_static_car(route, begin + ramp + EGO_FRONT + 3.0 + dims[0] / 2.0, 0.0, dims))
    oncoming.add(_oncoming_lane(world, fid, s))
  staging = traffic.Staging(
    ego=dataclasses.replace(ego, swerves=tuple(swerves)),
    statics=tuple(statics),
    clear_elements=clear | _clear_around(world, oncoming),
    clear_crosswalks=crosswalks | _crosswalks_on(world, oncoming),
  )
  info = {"lane": a.fid, "oncoming_lanes": sorted(int(f) for f in oncoming)}
  return staging, {**info, "time_offset_s": time_offset}


def _on(route: _Route, r: float) -> tuple[int, float]:
  j, s = route.locate(r)
  return route.route[j], s


def _crosswalks_on(world: World, lanes) -> frozenset:
  lanes = set(lanes)
  return frozenset(k for k, cw in enumerate(world.crosswalks) if lanes & set(cw.lanes))


def _edge_clip(world, rng, t_event, num_frames):
  outer = lambda f: _outermost(world, f)  # noqa: E731
  ramp, hold = float(rng.uniform(16.0, 20.0)), float(rng.uniform(4.0, 8.0))
  before, after = ramp / 2.0, ramp / 2.0 + hold + ramp
  plan = _plan(world, rng, outer, before, after, t_event, num_frames, min_speed=2.0)
  if plan is None:
    return None
  a, ego, route, where, clear, crosswalks, time_offset = plan
  swerves, clips = [], []
  for r in where:
    width = world.elements[_on(route, r)[0]].width
    clip = float(rng.uniform(0.35, 0.55))  # how far the right corners leave the road
    offset = -(width / 2.0 - EGO_HALF_WIDTH + clip)
    swerves.append(traffic.EgoSwerve(r - before - ego.s, ramp, hold, ramp, offset))
    clips.append(round(clip, 3))
  staging = traffic.Staging(
    ego=dataclasses.replace(ego, swerves=tuple(swerves)),
    clear_elements=clear,
    clear_crosswalks=crosswalks,
  )
  return staging, {"lane": a.fid, "clips_m": clips, "time_offset_s": time_offset}


def _lane_wander(world, rng, t_event, num_frames):
  anywhere = lambda f: True  # noqa: E731
  ramp = float(rng.uniform(12.0, 16.0))
  hold = float(rng.uniform(25.0, 40.0))  # 3 to 4 s at about 10 m/s
  before, after = 0.45 * ramp, 0.55 * ramp + hold + ramp
  plan = _plan(world, rng, anywhere, before, after, t_event, num_frames,
               spacing_m=before + after, min_speed=2.0)  # fmt: skip
  if plan is None:
    return None
  a, ego, route, where, clear, crosswalks, time_offset = plan
  drifts = [float(rng.uniform(0.7, 0.85)) for _ in where]
  swerves = tuple(
    traffic.EgoSwerve(r - before - ego.s, ramp, hold, ramp, d)
    for r, d in zip(where, drifts, strict=True)
  )
  staging = traffic.Staging(
    ego=dataclasses.replace(ego, swerves=swerves), clear_elements=clear, clear_crosswalks=crosswalks
  )
  info = {"lane": a.fid, "drifts_m": [round(d, 3) for d in drifts]}
  return staging, {**info, "time_offset_s": time_offset}


def _tailgate(world, rng, t_event, num_frames):
  duration = (num_frames - 1) * FRAME_S
  dims = _car(rng)
  headway, min_gap = float(rng.uniform(0.25, 0.4)), float(rng.uniform(0.8, 1.2))
  lanes = _lanes(world)
  a = lanes[int(rng.integers(len(lanes)))]
  v = float(rng.uniform(0.6, 0.8)) * a.speed_limit
  factor = min(0.95, v / a.speed_limit)
  s0 = float(rng.uniform(3.0, 0.4 * a.length))
  route_fids = _extend(world, rng, [a.fid], 900.0)
  gap = min_gap + headway * v + float(rng.uniform(0.0, 1.5))
  decel = float(rng.uniform(3.5, 5.0))
  stand = float(rng.uniform(0.5, 1.5))
  brakes, t0 = [], t_event - float(rng.uniform(0.5, 1.5))
  while t0 < duration - 1.0:
    brakes.append((t0, t0 + v / decel + stand, decel))
    t0 += v / decel + stand + float(rng.uniform(4.0, 6.0))
  route = _Route(world, route_fids)
  j, s = route.locate(s0 + EGO_FRONT + gap + dims[0] / 2.0)
  lead = traffic.StagedVehicle(route_fids[j:], s, v, factor, dims=dims, brakes=tuple(brakes))
  follow = (2.0, float(rng.uniform(4.0, 6.0)), headway, min_gap)
  ego = traffic.StagedVehicle(route_fids, s0, v, min(1.0, factor * 1.1), follow=follow)
  staging = traffic.Staging(
    ego=ego, actors=(lead,), clear_elements=_clear_around(world, {a.fid, route_fids[j]})
  )
  return staging, {"lane": a.fid, "headway_s": round(headway, 3), "decel": round(decel, 3)}


def _red_light_run(world, rng, t_event, num_frames):
  approaches = [
    (e, c)
    for e in _lanes(world)
    for c in world.successors[e.fid]
    if world.elements[c].has_light and world.elements[c].turn == "straight"
  ]
  if not approaches:
    return None
  a, c = approaches[int(rng.integers(len(approaches)))]
  con = world.elements[c]
  plan = world.signals[con.node]
  v = float(rng.uniform(0.65, 0.85)) * a.speed_limit
  s0 = a.length - 0.5 - EGO_FRONT - v * t_event  # the front at the stop line at t_event
  if s0 < 3.0:
    return None
  late = float(rng.uniform(0.3, 1.5))  # seconds after the light turned red
  slot = plan.green + YELLOW_S + 2.0  # green + yellow + all red
  end_of_yellow = plan.approaches.index(con.approach) * slot + plan.green + YELLOW_S
  t_first = (end_of_yellow - plan.offset - (t_event - late)) % plan.cycle
  t_first += plan.cycle * int(rng.integers(max(1, int(600.0 // plan.cycle))))
  route = _extend(world, rng, [a.fid, c], 900.0)
  incoming = [f for g in plan.approaches for f in world.group_lanes[g]]
  staging = traffic.Staging(
    ego=traffic.StagedVehicle(route, s0, v, min(0.95, v / a.speed_limit), runs_lights=True),
    clear_elements=_clear_around(world, incoming + list(world.successors[c])),
    clear_crosswalks=_crosswalks_on(world, incoming),
  )
  return staging, {"lane": a.fid, "connector": int(c), "late_s": round(late, 3),
                   "time_offset_s": float(t_first)}  # fmt: skip


STAGERS = {
  "red_light_run": _red_light_run,
  "oncoming_pass": _oncoming_pass,
  "edge_clip": _edge_clip,
  "tailgate": _tailgate,
  "contact": _contact,
  "lane_wander": _lane_wander,
}


def can_stage(family: str, world: World) -> bool:
  """Whether a world has a place for a violation family (lights, two-way roads: all have)."""
  if family == "red_light_run":
    return any(e.has_light and e.turn == "straight" for e in world.elements.values())
  return family in STAGERS


# ---------------------------------------------------------------------------------------------
# Finding the violations in a trace (the logged ego poses)


def _polygons(frame: traffic.FrameState, keep) -> list:
  return [
    (track, geo.box_polygons(*box[[0, 1, 6, 3, 4]]))
    for box, name, track in zip(frame.boxes, frame.names, frame.tracks, strict=True)
    if keep(name, track)
  ]


def _red_connector_hits(world: World, trace: traffic.Trace) -> list[int]:
  route = set(trace.ego_route)
  polys = {
    f: shapely.LineString(world.elements[f].centerline).buffer(
      world.elements[f].width / 2.0, cap_style="flat"
    )
    for f in route
    if world.elements[f].has_light
  }
  hits = []
  for k, f in enumerate(trace.frames):
    red = {int(c) for c, st in f.lights if st == RED and int(c) in polys}
    ego = traffic.ego_polygon(f.ego)
    if any(ego.intersects(polys[c]) for c in red):
      hits.append(k)
  return hits


def _ego_centre(pose) -> np.ndarray:
  x, y, yaw = pose
  d = traffic.EGO_REAR_AXLE_TO_CENTER
  return np.array([x + np.cos(yaw) * d, y + np.sin(yaw) * d])


def _oncoming_hits(world: World, trace: traffic.Trace, lanes) -> list[int]:
  polys = [
    shapely.LineString(world.elements[f].centerline).buffer(world.elements[f].width / 2.0)
    for f in lanes
  ]
  return [
    k
    for k, f in enumerate(trace.frames)
    if f.ego_speed > 6.5 and any(p.contains(shapely.Point(*_ego_centre(f.ego))) for p in polys)
  ]


def _off_road_hits(world: World, trace: traffic.Trace) -> list[int]:
  drivable = shapely.union_all(world.layers.layers["drivable_area"][0])
  hits = []
  for k, f in enumerate(trace.frames):
    corners = np.asarray(traffic.ego_polygon(f.ego).exterior.coords)[:4]
    if max(drivable.distance(shapely.Point(*p)) for p in corners) > 0.2:
      hits.append(k)
  return hits


def _lane_offset(world: World, f: traffic.FrameState) -> float:
  e = world.elements[f.ego_element]
  if e.is_connector:
    return 0.0
  return float(shapely.LineString(e.centerline).distance(shapely.Point(*_ego_centre(f.ego))))


def _wander_hits(world: World, trace: traffic.Trace) -> list[int]:
  off = [_lane_offset(world, f) > 0.6 for f in trace.frames]
  hits, run = [], []
  for k, o in enumerate([*off, False]):
    if o:
      run.append(k)
      continue
    if len(run) >= 5:  # 2 s and more
      hits += run
    run = []
  return hits


def _ttc_hits(trace: traffic.Trace, lead: str) -> list[int]:
  """Frames at which the ego, projected 0.3 / 0.6 / 0.9 s ahead at its speed, meets the lead
  where the lead then is (TTC's test on the 2 Hz frames, the lead linearly interpolated)."""
  frames = trace.frames
  hits = []
  for k, f in enumerate(frames[:-2]):
    if f.ego_speed < 0.5:
      continue
    for dt in (0.3, 0.6, 0.9):
      i = k + int(dt // FRAME_S)
      w = (dt % FRAME_S) / FRAME_S
      boxes = []
      for g in (frames[i], frames[i + 1]):
        at = np.flatnonzero(g.tracks == lead)
        boxes.append(g.boxes[at[0]] if len(at) else None)
      if boxes[0] is None or boxes[1] is None:
        continue
      box = (1.0 - w) * boxes[0] + w * boxes[1]
      x, y, yaw = f.ego
      moved = (x + np.cos(yaw) * f.ego_speed * dt, y + np.sin(yaw) * f.ego_speed * dt, yaw)
      if traffic.ego_polygon(moved).intersects(geo.box_polygons(*box[[0, 1, 6, 3, 4]])):
        hits.append(k)
        break
  return hits


def _contact_hits(trace: traffic.Trace) -> list[int]:
  statics = set(trace.staged_statics)
  hits = []
  for k, f in enumerate(trace.frames):
    ego = traffic.ego_polygon(f.ego)
    if f.ego_speed > 0.5 and any(
      ego.intersection(p).area > 0.05 for _, p in _polygons(f, lambda n, t: t in statics)
    ):
      hits.append(k)
  return hits


def violation_frames(family: str, trace: traffic.Trace, world: World, info: dict) -> list[int]:
  """Frames at which the logged ego breaks its family's rule (as the 2 Hz frames show it)."""
  if family == "red_light_run":
    return _red_connector_hits(world, trace)
  if family == "oncoming_pass":
    return _oncoming_hits(world, trace, info["oncoming_lanes"])
  if family == "edge_clip":
    return _off_road_hits(world, trace)
  if family == "tailgate":
    return _ttc_hits(trace, trace.staged_tracks[0])
  if family == "contact":
    return _contact_hits(trace)
  return _wander_hits(world, trace)


def token_frames(hits, num_frames: int) -> list[int]:
  """Frames whose token has a violation in its 4 s future (frames k + 1 .. k + 8)."""
  hits = set(hits)
  return [
    k
    for k in range(FIRST_TOKEN, num_frames - FUTURE_FRAMES)
    if hits & set(range(k + 1, k + FUTURE_FRAMES + 1))
  ]


def check(family: str, trace: traffic.Trace, world: World, info: dict) -> str | None:
  """Whether a trace shows its violation and nothing else that went wrong.

  Also records the violation frames and the labelled token frames in `info`.

  Returns:
    None if so, else what went wrong.
  """
  statics = set(trace.staged_statics)
  allowed = statics if family == "contact" else set()
  for k, f in enumerate(trace.frames):
    ego = traffic.ego_polygon(f.ego)
    for track, poly in _polygons(f, lambda n, t: t not in allowed):
      if ego.intersects(poly):
        return f"the ego touches an object other than its staged one ({track}) at frame {k}"
    movers = _polygons(f, lambda n, t: n in ("vehicle", "pedestrian") and t not in statics)
    for _, car in _polygons(f, lambda n, t: t in statics):
      if any(car.intersects(p) for _, p in movers):
        return f"a road user goes through a staged car at frame {k}"
  # The other rules that the 2 Hz frames can show broken stay unbroken.
  if family != "red_light_run" and _red_connector_hits(world, trace):
    return "the ego is on a red light's connector"
  if family != "edge_clip" and _off_road_hits(world, trace):
    return "the ego leaves the road"
  hits = violation_frames(family, trace, world, info)
  tokens = token_frames(hits, len(trace.frames))
  if not tokens:
    return f"no {family} violation in the future of any token"
  info["violation_frames"] = hits
  info["token_frames"] = tokens
  return None


def stage(family: str, world: World, rng: np.random.Generator, t_event: float, num_frames: int):
  """One draw of a violation family's staging, its first violation planned at about t_event.

  Returns:
    (staging, info) or None if this draw found no place.
  """
  return STAGERS[family](world, rng, t_event, num_frames)


__all__ = [
  "GROUP",
  "RULES",
  "VIOLATIONS",
  "can_stage",
  "check",
  "spots",
  "stage",
  "token_frames",
  "violation_frames",
]
