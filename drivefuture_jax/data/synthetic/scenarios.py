"""Scenario families of the synthetic world: events whose right response lies in the future.

Each family stages one event per log, at frame `event_frame` (4.5 to 5.5 s after the first
frame), so that the 4 s future of the tokens just before it holds the event while their present
does not show it yet; a planner that only reacts to what it sees gets them wrong:

- `lead_brake`: the car ahead on the ego's lane brakes hard (5.5 to 7 m/s^2) to a stop.
- `cut_in`: a slower car in the next lane moves into the ego's lane 7 to 12 m ahead of it.
- `ped_stepout`: a pedestrian hidden in front of a car parked at the kerb steps out across the
  ego's lane.
- `red_on_approach`: the ego's light turns yellow (then red) while the ego can still stop.
- `merge_gap`: a car beside and behind the ego on the other lane of a merge speeds up and takes
  the merge first; the ego has to yield.
- `default`: today's random world, unchanged.

`human_violations` (see `violations`) is six more families, off unless asked for, in which the
recorded human breaks one rule of the PDM score (runs a red light, passes through the oncoming
lane, clips the road edge, tailgates, scrapes a parked car, wanders out of its lane), so that
NAVSIM's human filter has something to filter.

The labelled tokens of a log are the 6 frames before the event (fewer in short logs): each has
the event and at least 1 s of the ego's response in its 4 s future.

A family builds a `traffic.Staging` (the ego, the actors, what to clear around them) and the log's
world clock; the generator simulates it and keeps it only if `check` finds the event in the
trace (the actor does what it should, the ego responds, nobody collides), drawing again from the
family's own random stream otherwise. The generator writes `scenario_labels.json` into the
OPENSCENE_DATA_ROOT: token -> family for the tokens whose 4 s future holds the event (all tokens
of `default` logs), and per log the family, event frame and the actors' track tokens.
`read_labels(root)` reads it back.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import shapely

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic import traffic, violations
from drivefuture_jax.data.synthetic.violations import VIOLATIONS
from drivefuture_jax.data.synthetic.world import GREEN, RED, YELLOW, World

DEFAULT = "default"
FAMILIES = ("lead_brake", "cut_in", "ped_stepout", "red_on_approach", "merge_gap")
NAMES = (DEFAULT, *FAMILIES, *VIOLATIONS)  # appended: a family's index seeds its streams
ALIASES = {"all": FAMILIES, violations.GROUP: VIOLATIONS}
LABELS_FILE = "scenario_labels.json"
LABELS_FORMAT = "drivefuture_jax/scenario_labels/v1"
FUTURE_FRAMES = 8  # NAVSIM's 4 s trajectory horizon at 2 Hz
FIRST_TOKEN = 3  # a token needs 3 history frames before it
RESPONSE_FRAMES = 2  # a labelled token's future holds at least 1 s of the response to the event
EVENT_FRAMES = (9, 11)  # event frame range: 6 tokens are labelled (5 in 18-frame logs)
TRIES = 24  # stagings drawn per log before giving up
EGO_FRONT = traffic.EGO_REAR_AXLE_TO_CENTER + traffic.EGO_LENGTH / 2.0
FRAME_S = traffic.DT * traffic.STEPS_PER_FRAME


class ScenarioLabelError(NavsimDataError):
  """A scenario_labels.json file is absent or malformed."""


def parse_scenarios(text: str | None) -> tuple[str, ...] | None:
  """Parses `--scenarios`: comma-separated family names, `all` for every foresight family,
  `human_violations` for every family in which the human breaks a rule.

  Args:
    text: e.g. "lead_brake,cut_in", "all", "all,default" or "human_violations,all"; None or ""
      for the default world.

  Returns:
    The families in order without repeats, or None for today's default world.

  Raises:
    ValueError: an unknown name (the message lists the valid ones).
  """
  if text is None or not text.strip():
    return None
  names: list[str] = []
  for item in (s.strip() for s in text.split(",") if s.strip()):
    expanded = ALIASES.get(item, (item,))
    for name in expanded:
      if name not in NAMES:
        raise ValueError(
          f"unknown scenario family {name!r} in --scenarios {text!r}; valid: "
          f"{', '.join(NAMES)}, or all (= {','.join(FAMILIES)}), or {violations.GROUP} "
          f"(= {','.join(VIOLATIONS)})"
        )
      if name not in names:
        names.append(name)
  return tuple(names)


def family_index(family: str) -> int:
  """Position of a family in NAMES (seeds the family's random streams)."""
  return NAMES.index(family)


def event_frame_range(num_frames: int) -> tuple[int, int]:
  """(lowest, highest) event frame of a log: late enough for tokens before it, early enough for
  the ego's response to be in the log."""
  hi = min(EVENT_FRAMES[1], num_frames - 10)
  return min(EVENT_FRAMES[0], hi), hi


def labelled_frames(event_frame: int, num_frames: int) -> range:
  """Frames whose token has the event, and 1 s of the response, in its 4 s future.

  That is the frames k with the event in (k, k + 8 - RESPONSE_FRAMES], history allowing.

  Args:
    event_frame: the frame at which the event starts.
    num_frames: frames in the log.

  Returns:
    The frame indices (the future of each lies inside the log).
  """
  return range(
    max(FIRST_TOKEN, event_frame - FUTURE_FRAMES + RESPONSE_FRAMES),
    min(event_frame, num_frames - FUTURE_FRAMES),
  )


@dataclasses.dataclass(frozen=True)
class StagedEvent:
  """One family's staged event in a log, before simulation.

  Attributes:
    family: the family name.
    staging: the ego and actors for `traffic.simulate`.
    time_offset_s: world clock at the first frame (phases the lights).
    event_frame: frame at which the event starts.
    info: JSON-able details for the labels and `check` (lane, connector fids, ...).
  """

  family: str
  staging: traffic.Staging
  time_offset_s: float
  event_frame: int
  info: dict


# ---------------------------------------------------------------------------------------------
# Staging


def _extend(world: World, rng: np.random.Generator, route: list, length_m: float) -> tuple:
  route = list(route)
  total = sum(world.elements[f].length for f in route)
  while total < length_m:
    nxt = world.successors[route[-1]]
    route.append(int(nxt[int(rng.integers(len(nxt)))]))
    total += world.elements[route[-1]].length
  return tuple(route)


def _dims(rng: np.random.Generator) -> tuple:
  return (
    float(rng.uniform(4.3, 5.0)),
    float(rng.uniform(1.8, 1.9)),
    float(rng.uniform(1.45, 1.8)),
  )


def _lanes(world: World) -> list:
  return [e for f, e in sorted(world.elements.items()) if not e.is_connector]


def _crosswalks_on(world: World, lanes) -> frozenset:
  lanes = set(lanes)
  return frozenset(k for k, cw in enumerate(world.crosswalks) if lanes & set(cw.lanes))


def _clear(world: World, lanes) -> frozenset:
  """The lanes and the connectors that leave or enter them."""
  out = set(lanes)
  for f in lanes:
    out |= set(world.successors[f]) | set(world.predecessors[f])
  return frozenset(out)


def _fit_speed(rng, limit: float, need) -> float | None:
  """The fastest speed in 0.55..0.85 of the limit (then down to 5 m/s) for which `need(v)` <= 0."""
  v = float(rng.uniform(0.55, 0.85)) * limit
  while v >= 5.0:
    if need(v) <= 0.0:
      return v
    v *= 0.9
  return None


def _lead_brake(world: World, rng: np.random.Generator, t_event: float) -> tuple | None:
  a = _lanes(world)[int(rng.integers(len(_lanes(world))))]
  decel = float(rng.uniform(5.5, 7.0))
  gap = float(rng.uniform(12.0, 20.0))
  dims = _dims(rng)

  def need(v):  # lane left over after the lead has stopped, with the ego starting at 3 m
    return 3.0 + EGO_FRONT + gap + dims[0] + v * t_event + v * v / (2.0 * decel) + 5.0 - a.length

  v = _fit_speed(rng, a.speed_limit, need)
  if v is None:
    return None
  s0 = 3.0 + float(rng.uniform(0.0, -need(v)))
  route = _extend(world, rng, [a.fid], 900.0)
  factor = min(0.95, v / a.speed_limit)
  ego = traffic.StagedVehicle(route, s0, v, factor)
  lead = traffic.StagedVehicle(
    route,
    s0 + EGO_FRONT + gap + dims[0] / 2.0,
    v,
    factor,
    dims=dims,
    brakes=((t_event, t_event + v / decel + 1.0, decel),),
  )
  group = world.group_lanes[a.group_fid]
  staging = traffic.Staging(
    ego=ego,
    actors=(lead,),
    clear_elements=_clear(world, group),
    clear_crosswalks=_crosswalks_on(world, group),
  )
  return staging, {"lane": a.fid, "decel": round(decel, 3)}


def _cut_in(world: World, rng: np.random.Generator, t_event: float) -> tuple | None:
  groups = [lanes for _, lanes in sorted(world.group_lanes.items()) if len(lanes) == 2]
  if not groups:
    return None
  lanes = groups[int(rng.integers(len(groups)))]
  k_a = int(rng.integers(2))
  a, b = world.elements[lanes[k_a]], world.elements[lanes[1 - k_a]]
  length = min(a.length, b.length)
  gap = float(rng.uniform(7.0, 12.0))
  slower = float(rng.uniform(0.7, 0.85))
  duration = float(rng.uniform(2.0, 3.0))
  dims = _dims(rng)

  def need(v):
    cut_at = 3.0 + v * t_event + EGO_FRONT + gap + dims[0] / 2.0
    return cut_at + slower * v * duration + dims[0] / 2.0 + 8.0 - length

  v = _fit_speed(rng, a.speed_limit, need)
  if v is None:
    return None
  s0 = 3.0 + float(rng.uniform(0.0, -need(v)))
  v_cut = slower * v
  s_cut = s0 + v * t_event + EGO_FRONT + gap + dims[0] / 2.0 - v_cut * t_event
  route = _extend(world, rng, [a.fid], 900.0)
  offset = (k_a - (1 - k_a)) * a.width  # lane k's centre is (k + 0.5) widths right of the middle
  cutter = traffic.StagedVehicle(
    _extend(world, rng, [b.fid], 300.0),
    s_cut * b.length / a.length,
    v_cut,
    v_cut / a.speed_limit,
    dims=dims,
    lane_change=(t_event, duration, route, offset),
  )
  staging = traffic.Staging(
    ego=traffic.StagedVehicle(route, s0, v, min(0.95, v / a.speed_limit)),
    actors=(cutter,),
    clear_elements=_clear(world, lanes),
    clear_crosswalks=_crosswalks_on(world, lanes),
  )
  return staging, {"lane": a.fid, "from_lane": b.fid}


def _ped_stepout(world: World, rng: np.random.Generator, t_event: float) -> tuple | None:
  outer = [e for e in _lanes(world) if world.group_lanes[e.group_fid][-1] == e.fid]
  a = outer[int(rng.integers(len(outer)))]
  n_lanes = len(world.group_lanes[a.group_fid])
  car = (float(rng.uniform(4.3, 5.0)), float(rng.uniform(1.75, 1.9)), float(rng.uniform(1.45, 1.8)))
  car_lateral = -(a.width / 2.0 + 0.4 + car[1] / 2.0)
  lead = float(rng.uniform(1.7, 2.4))  # seconds from the ego's front to the pedestrian at t_event

  def need(v):
    return 3.0 + EGO_FRONT + v * t_event + lead * v + 8.0 - a.length

  v = _fit_speed(rng, a.speed_limit, need)
  if v is None:
    return None
  s0 = 3.0 + float(rng.uniform(0.0, -need(v)))
  s_ped = s0 + EGO_FRONT + v * t_event + lead * v
  s_car = s_ped - 0.8 - car[0] / 2.0
  x, y, yaw = geo.pose_at(a.centerline, a.cum, s_car)
  car_xy = np.array([x - np.sin(yaw) * car_lateral, y + np.cos(yaw) * car_lateral])
  if len(world.cone_spots) and np.min(np.hypot(*(world.cone_spots[:, :2] - car_xy).T)) < 8.0:
    return None
  px, py, pyaw = geo.pose_at(a.centerline, a.cum, s_ped)
  base = np.array([px, py])
  normal = np.array([-np.sin(pyaw), np.cos(pyaw)])
  u0, u1 = car_lateral, (2 * n_lanes - 0.5) * a.width + 1.5  # kerb to the far side of the road
  walk = shapely.LineString([base + u0 * normal, base + u1 * normal])
  crossed = {}
  for e in _lanes(world):
    hit = walk.intersection(shapely.LineString(e.centerline))
    if hit.geom_type == "Point":
      p = np.array(hit.coords[0])
      crossed[e.fid] = (
        float(shapely.LineString(e.centerline).project(hit)),
        float((p - base) @ normal),
      )
  if a.fid not in crossed:
    return None
  ped = traffic.StagedPedestrian(
    base=(float(base[0]), float(base[1])),
    normal=(float(normal[0]), float(normal[1])),
    u0=u0,
    u1=u1,
    t0=t_event,
    speed=float(rng.uniform(1.3, 1.7)),
    height=float(rng.uniform(1.55, 1.85)),
    lanes=crossed,
  )
  route = _extend(world, rng, [a.fid], 900.0)
  staging = traffic.Staging(
    ego=traffic.StagedVehicle(route, s0, v, min(0.95, v / a.speed_limit)),
    pedestrians=(ped,),
    statics=(("vehicle", float(car_xy[0]), float(car_xy[1]), float(yaw), *car),),
    clear_elements=_clear(world, set(crossed) | set(world.group_lanes[a.group_fid])),
    clear_crosswalks=_crosswalks_on(world, crossed),
  )
  return staging, {"lane": a.fid}


def _red_on_approach(world: World, rng: np.random.Generator, t_event: float) -> tuple | None:
  approaches = [
    (e, c) for e in _lanes(world) for c in world.successors[e.fid] if world.elements[c].has_light
  ]
  a, c = approaches[int(rng.integers(len(approaches)))]
  con = world.elements[c]
  plan = world.signals[con.node]
  if t_event > plan.green - 0.5:
    return None  # the light must be green from the first frame on
  cushion = float(rng.uniform(0.0, 1.0))

  def gap_of(v):  # gap to the stop line at the change: can stop (< 3 m/s^2), would reach in 3 s
    return v * v / 6.0 + 4.0 + cushion * max(0.0, 3.0 * v - v * v / 6.0 - 4.0)

  def need(v):
    return 3.0 + v * t_event + EGO_FRONT + 0.5 + gap_of(v) - a.length

  v = _fit_speed(rng, a.speed_limit, need)
  if v is None:
    return None
  s0 = a.length - 0.5 - EGO_FRONT - gap_of(v) - v * t_event
  # The world clock at the first frame that ends this approach's green 0.05 s before t_event.
  slot = plan.green + 5.0  # green + YELLOW_S + ALL_RED_S
  end_of_green = plan.approaches.index(con.approach) * slot + plan.green
  t_first = (end_of_green - plan.offset - (t_event - 0.05)) % plan.cycle
  t_first += plan.cycle * int(rng.integers(max(1, int(600.0 // plan.cycle))))
  route = _extend(world, rng, [a.fid, c], 900.0)
  group = world.group_lanes[a.group_fid]
  staging = traffic.Staging(
    ego=traffic.StagedVehicle(route, s0, v, min(0.95, v / a.speed_limit)),
    clear_elements=_clear(world, group) | set(world.successors[c]),
    clear_crosswalks=_crosswalks_on(world, group),
  )
  return staging, {"lane": a.fid, "connector": int(c), "time_offset_s": float(t_first)}


def merge_sites(world: World) -> list:
  """(out lane, (connector, lane) pairs) of the unsignalised merges: two lanes of one group whose
  connectors join the same lane."""
  sites = []
  for o, preds in sorted(world.predecessors.items()):
    if world.elements[o].is_connector or len(preds) < 2:
      continue
    pairs = [(c, world.predecessors[c][0]) for c in preds if not world.elements[c].has_light]
    groups = {world.elements[lane].group_fid for _, lane in pairs}
    if len(pairs) >= 2 and len(groups) == 1 and len({lane for _, lane in pairs}) == len(pairs):
      sites.append((o, tuple(pairs)))
  return sites


def _merge_gap(world: World, rng: np.random.Generator, t_event: float) -> tuple | None:
  sites = merge_sites(world)
  if not sites:
    return None
  o, pairs = sites[int(rng.integers(len(sites)))]
  i = int(rng.integers(len(pairs)))
  (c_e, lane_e), (c_o, lane_o) = pairs[i], pairs[1 - i]
  a, b = world.elements[lane_e], world.elements[lane_o]
  ahead = float(rng.uniform(1.8, 2.6))  # seconds from the ego's front to the lane end at t_event
  behind = float(rng.uniform(3.0, 7.0))  # the other car's centre behind the ego's at t_event
  dims = _dims(rng)

  def need(v):
    return 3.0 + v * t_event + EGO_FRONT + ahead * v - a.length

  v = _fit_speed(rng, a.speed_limit, need)
  if v is None:
    return None
  s0 = a.length - EGO_FRONT - ahead * v - v * t_event
  s_other = s0 + traffic.EGO_REAR_AXLE_TO_CENTER - behind
  if s_other < dims[0] / 2.0:
    return None
  route = _extend(world, rng, [a.fid, c_e, o], 900.0)
  limit = a.speed_limit
  other = traffic.StagedVehicle(
    (b.fid, c_o, *route[2:]),
    s_other * b.length / a.length,
    v,
    v / limit,
    dims=dims,
    boost=(t_event, (v + 5.0) / limit, float(rng.uniform(2.6, 3.2))),
  )
  lanes = {a.fid, b.fid, o}
  staging = traffic.Staging(
    ego=traffic.StagedVehicle(route, s0, v, min(0.95, v / limit)),
    actors=(other,),
    clear_elements=_clear(world, lanes),
    clear_crosswalks=_crosswalks_on(world, lanes),
  )
  return staging, {"lane": a.fid, "out_lane": int(o)}


_STAGERS = {
  "lead_brake": _lead_brake,
  "cut_in": _cut_in,
  "ped_stepout": _ped_stepout,
  "red_on_approach": _red_on_approach,
  "merge_gap": _merge_gap,
}


def can_stage(family: str, world: World) -> bool:
  """Whether the world has a place for the family (a merge, two-lane roads, lights)."""
  if family in VIOLATIONS:
    return violations.can_stage(family, world)
  if family == "merge_gap":
    return bool(merge_sites(world))
  if family == "cut_in":
    return any(len(lanes) == 2 for lanes in world.group_lanes.values())
  if family == "red_on_approach":
    return any(e.has_light for e in world.elements.values())
  return family in _STAGERS


def stage(family: str, world: World, rng: np.random.Generator, num_frames: int) -> StagedEvent:
  """Draws one staging of a family in a world.

  Args:
    family: one of FAMILIES or VIOLATIONS.
    world: the road network.
    rng: the family's random stream for this log and try.
    num_frames: frames of the log.

  Returns:
    The staged event (for a violation family, `event_frame` is when the first violation is
    planned; `check` finds when it happens).

  Raises:
    ValueError: the world has no place for the family (`can_stage` is False) or no draw fitted.
  """
  lo, hi = event_frame_range(num_frames)
  for _ in range(50):  # sites are drawn until one fits (short lanes do not)
    event_frame = int(rng.integers(lo, hi + 1))
    if family in VIOLATIONS:
      made = violations.stage(family, world, rng, event_frame * FRAME_S, num_frames)
    else:
      made = _STAGERS[family](world, rng, event_frame * FRAME_S)
    if made is not None:
      staging, info = made
      offset = info.pop("time_offset_s", None)
      time_offset = float(rng.uniform(0.0, 600.0)) if offset is None else offset
      return StagedEvent(family, staging, time_offset, event_frame, info)
  raise ValueError(f"no place to stage {family} in the world of {world.location.name}")


# ---------------------------------------------------------------------------------------------
# Checking a simulated trace


def in_ego_frame(frame: traffic.FrameState, track: str) -> tuple | None:
  """(longitudinal, lateral, speed) of a track relative to the ego's rear axle, or None."""
  hits = np.flatnonzero(frame.tracks == track)
  if not len(hits):
    return None
  box, vel = frame.boxes[hits[0]], frame.velocities[hits[0]]
  x, y, yaw = frame.ego
  dx, dy = box[0] - x, box[1] - y
  return (
    float(np.cos(yaw) * dx + np.sin(yaw) * dy),
    float(-np.sin(yaw) * dx + np.cos(yaw) * dy),
    float(np.hypot(*vel)),
  )


def ego_decelerations(frames: list) -> np.ndarray:
  """(F,) ego deceleration between each frame and the one before (0 for the first), m/s^2."""
  speed = np.array([f.ego_speed for f in frames])
  return np.concatenate([[0.0], -np.diff(speed) / FRAME_S])


def lane_distance(world: World, lane: int, frame: traffic.FrameState, track: str) -> float:
  """Distance in metres from a track's box centre to a lane's centre line (inf if absent)."""
  hits = np.flatnonzero(frame.tracks == track)
  if not len(hits):
    return float("inf")
  line = shapely.LineString(world.elements[lane].centerline)
  return float(line.distance(shapely.Point(frame.boxes[hits[0], :2])))


def check(event: StagedEvent, trace: traffic.Trace, world: World) -> str | None:
  """Whether the simulated trace shows the staged event.

  Args:
    event: what was staged.
    trace: the simulated log (`traffic.simulate` with `event.staging`).
    world: the road network it was simulated in.

  Returns:
    None if the event happened as staged, else what went wrong. For a violation family
    (`violations.check`) the frames it happens at are put into `event.info`.
  """
  if event.family in VIOLATIONS:
    return violations.check(event.family, trace, world, event.info)
  frames, e = trace.frames, event.event_frame
  window = range(e, min(len(frames), e + FUTURE_FRAMES + 1))
  for k, f in enumerate(frames):
    ego = traffic.ego_polygon(f.ego)
    for box, name in zip(f.boxes, f.names, strict=True):
      if name in ("vehicle", "pedestrian") and ego.intersects(
        geo.box_polygons(*box[[0, 1, 6, 3, 4]])
      ):
        return f"the ego touches a {name} at frame {k}"
  if max(ego_decelerations(frames)[list(window)]) < 0.8:
    return "the ego does not slow down for the event"
  family, actor = event.family, (trace.staged_tracks or ("",))[0]
  rel = [in_ego_frame(f, actor) for f in frames]
  if family != "red_on_approach" and any(rel[k] is None for k in window):
    return "the actor leaves the scene"
  if family == "lead_brake":
    speeds = np.array([r[2] for r in rel[e - 1 : window[-1] + 1]])
    if speeds[0] < 3.0 or max(-np.diff(speeds[:5]) / FRAME_S) < 4.0:
      return "the lead does not brake hard from speed"
  elif family in ("cut_in", "ped_stepout"):
    lane, near = event.info["lane"], (0.5 if family == "cut_in" else 1.5)
    dist = [lane_distance(world, lane, f, actor) for f in frames]
    if dist[e - 1] < 2.0 or not any(rel[k][0] > 0 and dist[k] < near for k in window):
      return f"the {family} actor does not enter the ego's lane ahead of it"
    if family == "ped_stepout" and rel[e - 1][2] > 0.0:
      return "the pedestrian walks before the event"
  elif family == "red_on_approach":
    c = event.info["connector"]
    states = [dict(map(tuple, f.lights)).get(c) for f in frames]
    if states[e - 1] != GREEN or states[e] != YELLOW:
      return "the light does not turn yellow at the event"
    if frames[e].ego_element != event.info["lane"]:
      return "the ego is not approaching the light at the event"
    if any(st == RED and f.ego_element == c for st, f in zip(states, frames, strict=True)):
      return "the ego runs the red light"
  elif family == "merge_gap":
    if rel[e - 1][0] > 0.0 or rel[-1][0] < 0.0:
      return "the other car does not take the merge from behind the ego"
  return None


# ---------------------------------------------------------------------------------------------
# Labels


@dataclasses.dataclass(frozen=True)
class ScenarioLabels:
  """What `scenario_labels.json` says.

  Attributes:
    path: the file.
    families: the mix the world was generated with.
    tokens: token -> family, for the tokens whose 4 s future holds their log's event (every
      token of a `default` log).
    logs: log name -> {family, data_split, event_frame, tracks, ...}.
  """

  path: Path
  families: tuple
  tokens: dict
  logs: dict


def labels_path(root: str | Path) -> Path:
  """`<root>/scenario_labels.json` (root: an OPENSCENE_DATA_ROOT), or `root` if it is the file."""
  root = Path(root)
  return root if root.suffix == ".json" else root / LABELS_FILE


def write_labels(root: str | Path, families: tuple, logs: dict, tokens: dict) -> Path:
  """Writes `scenario_labels.json` under an OPENSCENE_DATA_ROOT.

  Args:
    root: the OPENSCENE_DATA_ROOT.
    families: the requested mix.
    logs: log name -> details (family, data_split, event_frame, ...).
    tokens: token -> family.

  Returns:
    The file's path.
  """
  path = labels_path(root)
  body = {
    "format": LABELS_FORMAT,
    "families": list(families),
    "future_frames": FUTURE_FRAMES,
    "logs": {k: logs[k] for k in sorted(logs)},
    "tokens": {k: tokens[k] for k in sorted(tokens)},
  }
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(body, indent=1) + "\n")
  return path


def read_labels(root: str | Path, *, required: bool = True) -> ScenarioLabels | None:
  """Reads `scenario_labels.json` from an OPENSCENE_DATA_ROOT.

  Args:
    root: the OPENSCENE_DATA_ROOT (or the file itself).
    required: raise when the file is absent (else return None: a default world has none).

  Returns:
    The labels, or None.

  Raises:
    ScenarioLabelError: the file is absent (when required) or malformed.
  """
  path = labels_path(root)
  fix = "regenerate it with python -m drivefuture_jax.data.synthetic --scenarios ..."
  if not path.is_file():
    if not required:
      return None
    raise ScenarioLabelError(f"{path} does not exist: {fix}")
  try:
    body = json.loads(path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ScenarioLabelError(f"{path} is not valid JSON ({e}): {fix}") from e
  if not isinstance(body, dict) or body.get("format") != LABELS_FORMAT:
    raise ScenarioLabelError(f"{path} is not a {LABELS_FORMAT} file: {fix}")
  tokens, logs, families = body.get("tokens"), body.get("logs"), body.get("families")
  if not isinstance(tokens, dict) or not isinstance(logs, dict) or not isinstance(families, list):
    raise ScenarioLabelError(f"{path} lacks its 'tokens', 'logs' or 'families' mapping: {fix}")
  for token, family in tokens.items():
    if family not in NAMES:
      raise ScenarioLabelError(
        f"{path}: token {token} has unknown family {family!r} (valid: {', '.join(NAMES)}): {fix}"
      )
  return ScenarioLabels(path, tuple(families), dict(tokens), dict(logs))


__all__ = [
  "ALIASES",
  "DEFAULT",
  "FAMILIES",
  "LABELS_FILE",
  "NAMES",
  "ScenarioLabelError",
  "ScenarioLabels",
  "StagedEvent",
  "VIOLATIONS",
  "can_stage",
  "check",
  "ego_decelerations",
  "event_frame_range",
  "family_index",
  "in_ego_frame",
  "labelled_frames",
  "labels_path",
  "merge_sites",
  "parse_scenarios",
  "read_labels",
  "stage",
  "write_labels",
]
