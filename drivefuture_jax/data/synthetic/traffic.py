"""Traffic of the synthetic world: vehicles, pedestrians, static objects and the ego driver.

The simulation runs at 10 Hz in arc-length coordinates along each vehicle's route through the
lane graph and is sampled at 2 Hz. Every vehicle (the ego included) drives with the Intelligent
Driver Model against the nearest obstacle ahead on its route: the vehicle in front (also one
merging from a sibling connector), the stop line of a red or yellow light it can still stop for,
and a crosswalk with a pedestrian on its lane. Curves lower the desired speed (2 m/s^2 lateral).
Some vehicles brake hard for a few seconds at random; a lead car placed in front of the ego often
does, so the ego's future depends on what happens ahead. Pedestrians cross mid-block crosswalks
when the approaching traffic can stop, others walk along the walkways; parked cars, cones and
barriers stand still. The logged ego keeps a few centimetres off its lane centre (`EgoWobble`),
as a human driver does; the simulation itself is lane-based, so the wobble moves only the logged
pose, never the traffic.

A `Staging` (built by `scenarios`) places the ego and scripted actors for one event: vehicles that
hold still during the warm-up, brake, change lanes into the ego's lane or speed up at a set time,
a pedestrian who steps across the road (vehicles yield to it) and extra static objects. It can
also make the ego drive as a careless human does (`scenarios`' human_violations): run red lights,
follow with a short headway and late braking, and leave its lane centre by scripted lateral
offsets (`EgoSwerve`: into the oncoming lane, over the road edge, towards the lane line) that move
the logged pose the way the wobble does. Without a staging nothing of this runs and the
simulation draws exactly the random numbers it always did.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic.world import GREEN, RED, YELLOW, World
from drivefuture_jax.geometry import principal_value

DT = 0.1
STEPS_PER_FRAME = 5  # 10 Hz simulation, 2 Hz frames
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 5.176, 2.297, 1.777
EGO_REAR_AXLE_TO_CENTER = 1.461
LOOKAHEAD_M = 70.0
LATERAL_ACCEL = 2.0
EGO_WOBBLE_BIAS_M = (0.02, 0.03)
EGO_WOBBLE_AMPLITUDE_M = (0.004, 0.008)
EGO_WOBBLE_WAVELENGTH_M = (40.0, 150.0)
EGO_WOBBLE_TERMS = 2
"""The logged ego's lateral offset from its lane centre: a constant bias of |b| in
EGO_WOBBLE_BIAS_M (random side) plus EGO_WOBBLE_TERMS slow sinusoids of distance driven, each of
amplitude in EGO_WOBBLE_AMPLITUDE_M and wavelength in EGO_WOBBLE_WAVELENGTH_M, so |offset| stays
within 0.4..4.6 cm and never crosses the centre. Without it the ego drives exactly on lane
centres, collinear to the last bit with the agents on its lane, a case real logs never show
(nuPlan's TTC relative angle is an unclipped arccos, NaN straight ahead)."""


@dataclasses.dataclass(frozen=True)
class TrafficConfig:
  """How busy and how eventful a log is.

  Attributes:
    spawn_gap: (min, max) spacing of vehicles along lanes in metres.
    lead_car_prob: probability that a car is placed in front of the ego.
    lead_brake_prob: probability that this lead car brakes hard during the log.
    brake_rate: hard-braking events per vehicle per minute (other vehicles).
    crossers_per_crosswalk: pedestrians using each mid-block crosswalk.
    walkers: pedestrians walking along walkways.
    parked_fraction: fraction of carpark stalls with a parked car.
    warmup_s: simulated seconds before the first frame.
  """

  spawn_gap: tuple[float, float] = (30.0, 70.0)
  lead_car_prob: float = 0.6
  lead_brake_prob: float = 0.6
  brake_rate: float = 0.5
  crossers_per_crosswalk: int = 1
  walkers: int = 6
  parked_fraction: float = 0.6
  warmup_s: float = 5.0


NORMAL = TrafficConfig()
HARD = TrafficConfig(
  spawn_gap=(18.0, 40.0),
  lead_car_prob=0.95,
  lead_brake_prob=0.9,
  brake_rate=1.5,
  crossers_per_crosswalk=2,
  walkers=10,
)


@dataclasses.dataclass(frozen=True)
class EgoWobble:
  """Smooth lateral offset of the logged ego from its lane centre, a function of distance driven.

  offset(s) = bias + sum_k amplitude_k * sin(wavenumber_k * s + phase_k), positive to the left.
  A function of distance, not time, so a standing ego stands still.

  Attributes:
    bias: constant offset in metres (|bias| > sum of the amplitudes).
    amplitudes: (K,) metres.
    wavenumbers: (K,) rad per metre driven.
    phases: (K,) rad.
  """

  bias: float
  amplitudes: tuple
  wavenumbers: tuple
  phases: tuple

  @classmethod
  def draw(cls, rng: np.random.Generator) -> EgoWobble:
    """A log's wobble (see EGO_WOBBLE_BIAS_M)."""
    side = 1.0 if rng.random() < 0.5 else -1.0
    bias = side * float(rng.uniform(*EGO_WOBBLE_BIAS_M))
    amplitudes = rng.uniform(*EGO_WOBBLE_AMPLITUDE_M, size=EGO_WOBBLE_TERMS)
    wavelengths = rng.uniform(*EGO_WOBBLE_WAVELENGTH_M, size=EGO_WOBBLE_TERMS)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=EGO_WOBBLE_TERMS)
    return cls(
      bias,
      tuple(float(a) for a in amplitudes),
      tuple(float(2.0 * np.pi / w) for w in wavelengths),
      tuple(float(p) for p in phases),
    )

  def offset(self, s: float) -> tuple[float, float, float]:
    """(offset, d offset / ds, d^2 offset / ds^2) at distance driven `s`."""
    a, k = np.asarray(self.amplitudes), np.asarray(self.wavenumbers)
    arg = k * s + np.asarray(self.phases)
    return (
      float(self.bias + np.sum(a * np.sin(arg))),
      float(np.sum(a * k * np.cos(arg))),
      float(-np.sum(a * k * k * np.sin(arg))),
    )

  def shift(self, pose: tuple, kappa: float, s: float, extra: tuple | None = None) -> tuple:
    """The lane-centre pose `pose` (curvature `kappa`) moved onto the offset path.

    With the centre c(s), its unit tangent t and left normal n, the path c + d n has the tangent
    t (1 - kappa d) + n d': the heading turns by atan2(d', 1 - kappa d), the speed scales by
    |that tangent| and the curvature is kappa + d'' to first order in d.

    Args:
      pose: (x, y, yaw) on the lane centre.
      kappa: the centre's curvature there.
      s: distance driven.
      extra: (d, d', d'') added to the wobble's offset (`EgoSwerve`s), or None.

    Returns:
      ((x, y, yaw), speed factor, curvature).
    """
    x, y, yaw = pose
    d, d1, d2 = self.offset(s)
    if extra is not None:
      d, d1, d2 = d + extra[0], d1 + extra[1], d2 + extra[2]
    along = 1.0 - kappa * d
    moved = (
      float(x - np.sin(yaw) * d),
      float(y + np.cos(yaw) * d),
      float(principal_value(yaw + np.arctan2(d1, along))),
    )
    return moved, float(np.hypot(along, d1)), kappa + d2


@dataclasses.dataclass(frozen=True)
class EgoSwerve:
  """A scripted lateral offset of the logged ego from its lane centre, over distance driven.

  The offset rises from 0 to `offset` over `ramp_in` metres from `start` (a quintic smoothstep:
  its slope and curvature are continuous), holds for `hold` metres and falls back over
  `ramp_out` metres; positive to the left. Like the wobble it moves only the logged pose.

  Attributes:
    start: distance driven (odometer, 0 at the first frame) where it begins.
    ramp_in: metres over which the offset builds up.
    hold: metres at the full offset.
    ramp_out: metres over which it goes back to 0.
    offset: metres, left positive.
  """

  start: float
  ramp_in: float
  hold: float
  ramp_out: float
  offset: float

  @property
  def end(self) -> float:
    """Distance driven where the offset is back to 0."""
    return self.start + self.ramp_in + self.hold + self.ramp_out

  def at(self, s: float) -> tuple[float, float, float]:
    """(offset, d offset / ds, d^2 offset / ds^2) at distance driven `s`."""
    hold_from = self.start + self.ramp_in
    fall_from = hold_from + self.hold
    if s <= self.start or s >= self.end:
      return 0.0, 0.0, 0.0
    if hold_from <= s <= fall_from:
      return self.offset, 0.0, 0.0
    if s < hold_from:
      length, u, sign = self.ramp_in, (s - self.start) / self.ramp_in, 1.0
    else:
      length, u, sign = self.ramp_out, 1.0 - (s - fall_from) / self.ramp_out, -1.0
    d = self.offset * u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    d1 = sign * self.offset / length * 30.0 * u * u * (1.0 - u) ** 2
    d2 = self.offset / (length * length) * 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return float(d), float(d1), float(d2)


def swerve_offset(swerves: tuple, s: float) -> tuple[float, float, float]:
  """Sum of `EgoSwerve.at` over a staging's swerves."""
  d = d1 = d2 = 0.0
  for sw in swerves:
    a, b, c = sw.at(s)
    d, d1, d2 = d + a, d1 + b, d2 + c
  return d, d1, d2


@dataclasses.dataclass(frozen=True)
class StagedVehicle:
  """A vehicle placed by a `Staging` at the first frame (times relative to the first frame).

  Attributes:
    route: element fids it drives along, from the one it starts on.
    s: arc length on `route[0]` at the first frame (centre; rear axle for the ego).
    v: speed at the first frame in m/s.
    speed_factor: desired speed over the speed limit.
    dims: (length, width, height) in metres (ignored for the ego).
    brakes: (t0, t1, deceleration) hard-braking windows.
    lane_change: (t0, duration, target route, lateral offset) or (): at t0 the vehicle moves onto
      `target route[0]` (a lane beside the one it is on, `lateral offset` metres to the left of
      it) at the same fraction of the lane and drifts over onto its centre within `duration`.
    boost: (t0, speed factor, maximum acceleration) or (): from t0 it wants to go faster.
    runs_lights: drives through red and yellow lights (a careless ego).
    follow: (a_max, b, headway, min_gap) of its IDM instead of the defaults (a tailgating ego
      brakes late and keeps a short gap), or ().
    swerves: `EgoSwerve`s of the logged ego (ego only).
  """

  route: tuple
  s: float
  v: float
  speed_factor: float
  dims: tuple = (4.7, 1.9, 1.6)
  brakes: tuple = ()
  lane_change: tuple = ()
  boost: tuple = ()
  runs_lights: bool = False
  follow: tuple = ()
  swerves: tuple = ()


@dataclasses.dataclass(frozen=True)
class StagedPedestrian:
  """A pedestrian who stands still, then walks straight across the road from time t0.

  The position is `base + u * normal` with u going from `u0` to `u1` at `speed`; a vehicle on a
  lane in `lanes` yields while the pedestrian is within the lane's half width + 1 m of its centre.

  Attributes:
    base: (x, y) reference point of the walking line.
    normal: (x, y) unit vector along which the pedestrian walks.
    u0: start position along `normal`.
    u1: end position along `normal` (where it stops).
    t0: seconds after the first frame at which it starts walking.
    speed: walking speed in m/s.
    height: metres.
    lanes: lane fid -> (arc length where the walking line crosses it, u of the lane centre).
  """

  base: tuple
  normal: tuple
  u0: float
  u1: float
  t0: float
  speed: float
  height: float
  lanes: dict


@dataclasses.dataclass(frozen=True)
class Staging:
  """The ego and the scripted actors of one staged event (see `scenarios`).

  Attributes:
    ego: where the ego starts (its route and speed); it holds still during the warm-up.
    actors: other vehicles placed for the event (they hold still during the warm-up too).
    pedestrians: pedestrians placed for the event.
    statics: (name, x, y, yaw, length, width, height) of extra static objects.
    clear_elements: lanes and connectors from which the random traffic is removed.
    clear_crosswalks: crosswalk indices whose random crossers are removed.
  """

  ego: StagedVehicle
  actors: tuple = ()
  pedestrians: tuple = ()
  statics: tuple = ()
  clear_elements: frozenset = frozenset()
  clear_crosswalks: frozenset = frozenset()


@dataclasses.dataclass
class _Vehicle:
  track: str
  length: float
  width: float
  height: float
  route: list
  idx: int
  s: float
  v: float
  front: float
  rear: float
  speed_factor: float
  a_max: float = 1.5
  b: float = 2.0
  headway: float = 1.3
  min_gap: float = 2.5
  a: float = 0.0
  brakes: tuple = ()
  committed: set = dataclasses.field(default_factory=set)
  is_ego: bool = False
  odometer: float = 0.0  # metres driven since spawning
  hold_until: float = -np.inf  # a staged vehicle stands still until the first frame
  lane_change: tuple = ()  # (t0, t1, target route, lateral offset), absolute times
  boost: tuple = ()  # (t0, speed factor, maximum acceleration), absolute time
  lateral: float = 0.0  # offset from the lane centre during a lane change (left positive)
  lateral_rate: float = 0.0  # its time derivative
  runs_lights: bool = False  # a careless staged ego ignores the lights


@dataclasses.dataclass
class _Pedestrian:
  track: str
  height: float
  crosswalk: int = -1
  u: float = 0.0
  direction: float = 1.0
  crossing: bool = False
  timer: float = 0.0
  jitter: float = 0.0
  path: np.ndarray | None = None
  cum: np.ndarray | None = None
  s: float = 0.0
  speed: float = 1.3
  stepout: StagedPedestrian | None = None  # a staged pedestrian walking across the road
  t0: float = 0.0  # absolute time at which a staged pedestrian starts walking


@dataclasses.dataclass(frozen=True)
class FrameState:
  """World state at one 2 Hz frame, in global coordinates.

  Attributes:
    time_s: seconds since the first frame.
    ego: (x, y, yaw) of the ego rear axle (moved by the simulation's EgoWobble, if any).
    ego_speed: m/s along the heading.
    ego_accel: (longitudinal, lateral) acceleration in m/s^2, ego frame.
    ego_yaw_rate: rad/s.
    ego_element: fid of the lane or connector the ego is on.
    boxes: (N, 7) object boxes x, y, z, length, width, height, yaw (global).
    velocities: (N, 2) object velocities (global).
    names: (N,) NAVSIM class names.
    tracks: (N,) track tokens.
    lights: (K, 2) int (connector fid, state GREEN/YELLOW/RED) of every signalised connector.
    command: one-hot (4,) driving command (left, forward, right, unknown).
    ego_odometer: metres the ego has driven (since the first frame for a staged ego).
  """

  time_s: float
  ego: tuple
  ego_speed: float
  ego_accel: tuple
  ego_yaw_rate: float
  ego_element: int
  boxes: np.ndarray
  velocities: np.ndarray
  names: np.ndarray
  tracks: np.ndarray
  lights: np.ndarray
  command: np.ndarray
  ego_odometer: float = 0.0


@dataclasses.dataclass(frozen=True)
class Trace:
  """A simulated log: the frames and the ego route.

  Attributes:
    frames: one state per 2 Hz frame.
    route_roadblocks: lane group / lane group connector fids along the ego route, in order.
    ego_route: element fids of the ego route.
    staged_tracks: track tokens of a staging's actors, then of its pedestrians (in its order).
    staged_statics: track tokens of a staging's static objects (in its order).
  """

  frames: list
  route_roadblocks: list
  ego_route: list
  staged_tracks: tuple = ()
  staged_statics: tuple = ()


def _token(rng: np.random.Generator) -> str:
  return rng.bytes(8).hex()


_CURVE_SPEEDS: dict = {}  # id(world) -> (world, {fid: speed}); a world's curves never change


def _curve_speeds(world: World) -> dict:
  """{fid: the speed at which the element's sharpest curve has LATERAL_ACCEL}, per world."""
  if id(world) not in _CURVE_SPEEDS:
    speeds = {
      f: Simulation._element_curve_speed(e.centerline, e.cum) for f, e in world.elements.items()
    }
    _CURVE_SPEEDS[id(world)] = (world, speeds)
  return _CURVE_SPEEDS[id(world)][1]


class Simulation:
  """One log's traffic in a world.

  Args:
    world: the road network.
    rng: random generator of this log (all randomness comes from it).
    config: traffic density and events.
    time_offset_s: world clock at the first frame (phases the traffic lights).
    duration_s: seconds from the first to the last frame.
    wobble: the logged ego's offset from its lane centre (None: exactly on it).
    staging: a staged event (None: the random traffic only).
  """

  def __init__(
    self,
    world: World,
    rng: np.random.Generator,
    config: TrafficConfig,
    time_offset_s: float,
    duration_s: float,
    wobble: EgoWobble | None = None,
    staging: Staging | None = None,
  ):
    self.world = world
    self.rng = rng
    self.wobble = wobble
    self.config = config
    self.t = time_offset_s - config.warmup_s
    self.t_first = time_offset_s
    self.duration = duration_s
    self._curve_speed = _curve_speeds(world)
    self._siblings = {}
    for f, e in world.elements.items():
      if e.is_connector:
        out = world.successors[f][0]
        self._siblings[f] = [c for c in world.predecessors[out] if c != f]
    self._lane_crosswalks = {}
    for k, cw in enumerate(world.crosswalks):
      for lf, (s0, s1, u) in cw.lanes.items():
        self._lane_crosswalks.setdefault(lf, []).append((s0, s1, u, k))
    self.vehicles: list[_Vehicle] = []
    self.pedestrians: list[_Pedestrian] = []
    self._stepout_lanes: dict = {}  # lane fid -> [(s, u of the lane centre, pedestrian)]
    self._scripted: list[_Vehicle] = []
    self.staged_tracks: tuple = ()
    self.staged_statics: tuple = ()  # track tokens of a staging's static objects
    self.swerves: tuple = ()  # the staged ego's EgoSwerves
    self._spawn()
    if staging is not None:
      self._stage(staging)

  @staticmethod
  def _element_curve_speed(points: np.ndarray, cum: np.ndarray) -> float:
    if cum[-1] < 4.0:
      return 30.0
    ss = np.linspace(0.0, cum[-1], max(3, int(cum[-1] / 2.0)))
    kappa = max(abs(geo.curvature_at(points, cum, s, ds=3.0)) for s in ss)
    return float(np.sqrt(LATERAL_ACCEL / max(kappa, 1e-4)))

  # ---- set-up -------------------------------------------------------------------------------

  def _random_route(self, start: int, length_m: float) -> list:
    route, total = [start], self.world.elements[start].length
    while total < length_m:
      nxt = self.world.successors[route[-1]]
      route.append(int(nxt[int(self.rng.integers(len(nxt)))]))
      total += self.world.elements[route[-1]].length
    return route

  def _vehicle_dims(self) -> tuple[float, float, float]:
    if self.rng.uniform() < 0.1:
      return float(self.rng.uniform(7.5, 10.0)), 2.5, float(self.rng.uniform(2.8, 3.4))
    return (
      float(self.rng.uniform(4.2, 5.2)),
      float(self.rng.uniform(1.8, 2.1)),
      float(self.rng.uniform(1.45, 1.9)),
    )

  def _brake_events(self, count: float) -> tuple:
    n = int(self.rng.poisson(count))
    start, end = self.t_first - 2.0, self.t_first + self.duration
    events = []
    for _ in range(n):
      t0 = float(self.rng.uniform(start, end))
      events.append((t0, t0 + float(self.rng.uniform(2.0, 4.5)), float(self.rng.uniform(3.0, 5.5))))
    return tuple(events)

  def _spawn(self) -> None:
    w, cfg, rng = self.world, self.config, self.rng
    lanes = sorted(f for f, e in w.elements.items() if not e.is_connector)
    ego_lane = int(lanes[int(rng.integers(len(lanes)))])
    ego_s = float(rng.uniform(3.0, 0.45 * w.elements[ego_lane].length))
    limit = w.elements[ego_lane].speed_limit
    ego = _Vehicle(
      track=_token(rng),
      length=EGO_LENGTH,
      width=EGO_WIDTH,
      height=EGO_HEIGHT,
      route=self._random_route(ego_lane, 900.0),
      idx=0,
      s=ego_s,
      v=float(rng.uniform(0.4, 0.8)) * limit,
      front=EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2.0,
      rear=EGO_REAR_AXLE_TO_CENTER - EGO_LENGTH / 2.0,
      speed_factor=0.95,
      a_max=1.4,
      b=2.2,
      headway=1.5,
      min_gap=3.0,
      is_ego=True,
    )
    self.ego = ego
    self.vehicles.append(ego)
    duration_min = (self.duration + cfg.warmup_s) / 60.0
    if rng.uniform() < cfg.lead_car_prob:
      gap = float(rng.uniform(14.0, 30.0))
      idx, s = 0, ego_s + gap
      while s > w.elements[ego.route[idx]].length:
        s -= w.elements[ego.route[idx]].length
        idx += 1
      length, width, height = self._vehicle_dims()
      brakes = ()
      if rng.uniform() < cfg.lead_brake_prob:
        t0 = float(rng.uniform(self.t_first + 1.0, self.t_first + max(1.5, self.duration - 6.0)))
        brakes = ((t0, t0 + float(rng.uniform(2.5, 5.0)), float(rng.uniform(3.0, 5.0))),)
      self.vehicles.append(
        _Vehicle(
          track=_token(rng),
          length=length,
          width=width,
          height=height,
          route=list(ego.route[idx:]),
          idx=0,
          s=s,
          v=ego.v,
          front=length / 2.0,
          rear=-length / 2.0,
          speed_factor=float(rng.uniform(0.8, 1.0)),
          brakes=brakes,
        )
      )
    for lf in lanes:
      e = w.elements[lf]
      s = float(rng.uniform(4.0, 12.0))
      while s < e.length - 5.0:
        clear = all(not (v.route[v.idx] == lf and abs(v.s - s) < 14.0) for v in self.vehicles)
        if clear:
          length, width, height = self._vehicle_dims()
          self.vehicles.append(
            _Vehicle(
              track=_token(rng),
              length=length,
              width=width,
              height=height,
              route=self._random_route(lf, 300.0),
              idx=0,
              s=s,
              v=float(rng.uniform(0.3, 0.8)) * e.speed_limit,
              front=length / 2.0,
              rear=-length / 2.0,
              speed_factor=float(rng.uniform(0.85, 1.05)),
              headway=float(rng.uniform(1.0, 1.6)),
              a_max=float(rng.uniform(1.2, 2.0)),
              brakes=self._brake_events(cfg.brake_rate * duration_min),
            )
          )
        s += float(rng.uniform(*cfg.spawn_gap))
    for k, cw in enumerate(w.crosswalks):
      if not cw.mid_block:
        continue
      for _ in range(cfg.crossers_per_crosswalk):
        side = float(rng.choice([-1.0, 1.0]))
        self.pedestrians.append(
          _Pedestrian(
            track=_token(rng),
            height=float(rng.uniform(1.55, 1.9)),
            crosswalk=k,
            u=side * cw.half_length,
            direction=-side,
            timer=float(rng.uniform(0.5, 6.0)),
            jitter=float(rng.uniform(-1.0, 1.0)),
            speed=float(rng.uniform(1.1, 1.6)),
          )
        )
    paths = w.walk_paths
    for k in rng.choice(len(paths), size=min(cfg.walkers, len(paths)), replace=False):
      path = paths[int(k)]
      cum = geo.arc_length(path)
      self.pedestrians.append(
        _Pedestrian(
          track=_token(rng),
          height=float(rng.uniform(1.55, 1.9)),
          path=path,
          cum=cum,
          s=float(rng.uniform(0.0, cum[-1])),
          direction=float(rng.choice([-1.0, 1.0])),
          speed=float(rng.uniform(1.0, 1.5)),
        )
      )
    n_spots = len(w.parking_spots)
    taken = np.sort(rng.choice(n_spots, size=int(cfg.parked_fraction * n_spots), replace=False))
    statics = []
    for i in taken:
      length, width, height = self._vehicle_dims()
      length = min(length, 5.2)
      x, y, yaw = w.parking_spots[i]
      statics.append(("vehicle", x, y, yaw, length, min(width, 2.1), min(height, 1.9)))
    for x, y, yaw in w.cone_spots:
      statics.append(("traffic_cone", x, y, yaw, 0.4, 0.4, 0.7))
    for x, y, yaw in w.barrier_spots:
      statics.append(("barrier", x, y, yaw, 2.0, 0.5, 1.0))
    self.statics = [(_token(rng), *s) for s in statics]

  def _stage(self, staging: Staging) -> None:
    """Replaces the random ego by the staged one, clears its surroundings, adds the actors."""
    rng, t_first = self.rng, self.t_first

    def vehicle(spec: StagedVehicle, is_ego: bool) -> _Vehicle:
      if is_ego:
        length, width, height = EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT
        front, rear = EGO_REAR_AXLE_TO_CENTER + length / 2.0, EGO_REAR_AXLE_TO_CENTER - length / 2.0
      else:
        length, width, height = spec.dims
        front, rear = length / 2.0, -length / 2.0
      v = _Vehicle(
        track=self.ego.track if is_ego else _token(rng),
        length=length,
        width=width,
        height=height,
        route=list(spec.route),
        idx=0,
        s=spec.s,
        v=spec.v,
        front=front,
        rear=rear,
        speed_factor=spec.speed_factor,
        brakes=tuple((t_first + a, t_first + b, d) for a, b, d in spec.brakes),
        is_ego=is_ego,
        hold_until=t_first,
      )
      if is_ego:
        v.a_max, v.b, v.headway, v.min_gap = spec.follow or (1.4, 2.2, 1.5, 3.0)
      elif spec.follow:
        v.a_max, v.b, v.headway, v.min_gap = spec.follow
      v.runs_lights = spec.runs_lights
      if spec.lane_change:
        t0, duration, target, offset = spec.lane_change
        v.lane_change = (t_first + t0, t_first + t0 + duration, tuple(target), offset)
      if spec.boost:
        v.boost = (t_first + spec.boost[0], *spec.boost[1:])
      if v.lane_change or v.boost:
        self._scripted.append(v)
      return v

    ego = vehicle(staging.ego, True)
    keep = [
      v
      for v in self.vehicles[1:]
      if v.route[v.idx] not in staging.clear_elements
      and not any(f in staging.clear_elements for f in v.route[v.idx : v.idx + 2])
    ]
    actors = [vehicle(spec, False) for spec in staging.actors]
    self.ego = ego
    self.vehicles = [ego, *actors, *keep]
    self.pedestrians = [
      p
      for p in self.pedestrians
      if p.path is not None or p.crosswalk not in staging.clear_crosswalks
    ]
    tracks = [a.track for a in actors]
    for spec in staging.pedestrians:
      p = _Pedestrian(
        track=_token(rng), height=spec.height, u=spec.u0, speed=spec.speed, stepout=spec
      )
      p.t0 = t_first + spec.t0
      p.direction = 1.0 if spec.u1 >= spec.u0 else -1.0
      self.pedestrians.append(p)
      tracks.append(p.track)
      for lf, (s, u) in spec.lanes.items():
        self._stepout_lanes.setdefault(lf, []).append((s, u, p))
    staged_statics = [(_token(rng), *obj) for obj in staging.statics]
    self.statics += staged_statics
    self.staged_tracks = tuple(tracks)
    self.staged_statics = tuple(s[0] for s in staged_statics)
    self.swerves = tuple(staging.ego.swerves)

  def _run_scripts(self) -> None:
    """Lane changes and speed-ups of staged vehicles at their times."""
    for v in self._scripted:
      if v.boost and self.t >= v.boost[0]:
        v.speed_factor, v.a_max = v.boost[1], v.boost[2]
        v.boost = ()
      if not v.lane_change:
        continue
      t0, t1, target, offset = v.lane_change
      if self.t < t0:
        continue
      if v.route[v.idx] != target[0] and v.lateral == 0.0:
        # Switch onto the target lane at the same fraction of the lane (parallel lanes only).
        source, dest = self.world.elements[v.route[v.idx]], self.world.elements[target[0]]
        if source.is_connector or source.group_fid != dest.group_fid:
          v.lane_change = ()
          continue
        v.s = v.s * dest.length / source.length
        v.route, v.idx = list(target), 0
        v.lateral = offset
      p = min(1.0, (self.t - t0) / (t1 - t0))
      v.lateral = offset * 0.5 * (1.0 + np.cos(np.pi * p))
      v.lateral_rate = -offset * 0.5 * np.pi / (t1 - t0) * np.sin(np.pi * p)
      if p >= 1.0:
        v.lateral, v.lateral_rate, v.lane_change = 0.0, 0.0, ()

  # ---- dynamics -----------------------------------------------------------------------------

  def _occupancy(self) -> dict:
    occ = {}
    for v in self.vehicles:
      occ.setdefault(v.route[v.idx], []).append(v)
    return occ

  def _crosswalk_blocked(self, k: int, u_lane: float, half_width: float) -> bool:
    for p in self.pedestrians:
      if p.crosswalk == k and p.crossing and abs(p.u - u_lane) < half_width + 2.5:
        return True
    return False

  def _extend_route(self, v: _Vehicle) -> None:
    ahead = sum(self.world.elements[f].length for f in v.route[v.idx :]) - v.s
    while ahead < LOOKAHEAD_M + 40.0:
      nxt = self.world.successors[v.route[-1]]
      v.route.append(int(nxt[int(self.rng.integers(len(nxt)))]))
      ahead += self.world.elements[v.route[-1]].length

  def _acceleration(self, v: _Vehicle, occ: dict) -> float:
    w = self.world
    e0 = w.elements[v.route[v.idx]]
    v0 = max(0.5, v.speed_factor * min(e0.speed_limit, self._curve_speed[e0.fid]))
    obstacles = []  # (gap, obstacle speed)
    base = -v.s
    j = v.idx
    while base < LOOKAHEAD_M and j < len(v.route):
      fid = v.route[j]
      e = w.elements[fid]
      if j > v.idx:
        # Slow down before a slower element (curve) so that its speed is reached at its start.
        vc = v.speed_factor * min(e.speed_limit, self._curve_speed[fid])
        dist = max(base - v.front, 0.0)
        v0 = min(v0, max(0.5, float(np.sqrt(vc * vc + 2.0 * 1.5 * dist))))
      for other in occ.get(fid, ()):
        if other is v:
          continue
        d = base + other.s
        if d > 0.0:
          obstacles.append((d + other.rear - v.front, other.v))
      if e.is_connector:
        for sib in self._siblings[fid]:
          for other in occ.get(sib, ()):
            d = base + other.s * e.length / w.elements[sib].length
            if d > 0.0:
              obstacles.append((d + other.rear - v.front, other.v))
      if e.has_light and j > v.idx and fid not in v.committed and not v.runs_lights:
        state = w.light_state(fid, self.t)
        if state != GREEN:
          gap = base - v.front - 0.5
          need = v.v * v.v / (2.0 * max(gap, 0.1))
          limit = 3.0 if state == YELLOW else 6.5
          if need > limit and gap < v.v * 4.0:
            v.committed.add(fid)
          else:
            obstacles.append((gap, 0.0))
      for s0, s1, u, k in self._lane_crosswalks.get(fid, ()):
        if base + s1 + v.rear > 0.0 and base + s0 - v.front > -0.5:
          if self._crosswalk_blocked(k, u, e.width / 2.0):
            obstacles.append((base + s0 - 1.5 - v.front, 0.0))
      for s_p, u_lane, p in self._stepout_lanes.get(fid, ()):
        if base + s_p + v.rear > 0.0 and abs(p.u - u_lane) < e.width / 2.0 + 1.0:
          obstacles.append((base + s_p - 1.0 - v.front, 0.0))
      base += e.length
      j += 1
    a = v.a_max * (1.0 - (v.v / v0) ** 4)
    for gap, v_obs in obstacles:
      s_star = v.min_gap + v.v * v.headway + v.v * (v.v - v_obs) / (2.0 * np.sqrt(v.a_max * v.b))
      a_obs = v.a_max * (1.0 - (v.v / v0) ** 4 - (max(s_star, 0.0) / max(gap, 0.2)) ** 2)
      a = min(a, a_obs)
    for t0, t1, decel in v.brakes:
      if t0 <= self.t < t1:
        a = min(a, -decel)
    return float(np.clip(a, -8.0, v.a_max))

  def _step_pedestrians(self) -> None:
    w = self.world
    for p in self.pedestrians:
      if p.stepout is not None:
        if self.t >= p.t0 and p.direction * (p.stepout.u1 - p.u) > 0.0:
          p.u += p.direction * p.speed * DT
        continue
      if p.path is not None:
        p.s += p.direction * p.speed * DT
        if p.s < 0.0 or p.s > p.cum[-1]:
          p.direction = -p.direction
          p.s = float(np.clip(p.s, 0.0, p.cum[-1]))
        continue
      cw = w.crosswalks[p.crosswalk]
      if p.crossing:
        p.u += p.direction * p.speed * DT
        if p.direction * p.u >= cw.half_length:
          p.crossing = False
          p.direction = -p.direction
          p.timer = float(self.rng.uniform(3.0, 10.0))
      else:
        p.timer -= DT
        if p.timer <= 0.0 and self._safe_to_cross(cw):
          p.crossing = True

  def _safe_to_cross(self, cw) -> bool:
    w = self.world
    for v in self.vehicles:
      fid = v.route[v.idx]
      for lf, (s0, _s1, _u) in cw.lanes.items():
        if fid == lf:
          dist = s0 - v.s - v.front
        elif lf in w.successors.get(fid, ()) or (
          v.idx + 1 < len(v.route) and v.route[v.idx + 1] == lf
        ):
          dist = w.elements[fid].length - v.s + s0 - v.front
        else:
          continue
        if -v.length - 6.0 < dist < max(4.0 * v.v, v.v * v.v / 5.0 + 6.0):
          return False
    return True

  def step(self) -> None:
    """Advances the world by one 10 Hz step."""
    if self._scripted:
      self._run_scripts()
    occ = self._occupancy()
    accels = [self._acceleration(v, occ) for v in self.vehicles]
    for v, a in zip(self.vehicles, accels, strict=True):
      if self.t < v.hold_until:
        continue
      v_new = max(0.0, v.v + a * DT)
      v.a = (v_new - v.v) / DT
      ds = 0.5 * (v.v + v_new) * DT
      v.s += ds
      v.odometer += ds
      v.v = v_new
      while v.s > self.world.elements[v.route[v.idx]].length:
        v.s -= self.world.elements[v.route[v.idx]].length
        v.committed.discard(v.route[v.idx])
        v.idx += 1
        if v.idx >= len(v.route) - 1 and not v.is_ego:
          self._extend_route(v)
      if not v.is_ego:
        self._extend_route(v)
    self._step_pedestrians()
    self.t += DT

  # ---- sampling -----------------------------------------------------------------------------

  def _pose(self, v: _Vehicle) -> tuple[float, float, float]:
    e = self.world.elements[v.route[v.idx]]
    x, y, yaw = geo.pose_at(e.centerline, e.cum, v.s)
    if v.lateral:
      x, y = x - np.sin(yaw) * v.lateral, y + np.cos(yaw) * v.lateral
      yaw = float(principal_value(yaw + np.arctan2(v.lateral_rate, max(v.v, 1.0))))
    return x, y, yaw

  def _ego_command(self) -> np.ndarray:
    ego = self.ego
    x, y, yaw = self._pose(ego)
    target, j = ego.s + 20.0, ego.idx
    while j < len(ego.route) - 1 and target > self.world.elements[ego.route[j]].length:
      target -= self.world.elements[ego.route[j]].length
      j += 1
    e = self.world.elements[ego.route[j]]
    tx, ty, _ = geo.pose_at(e.centerline, e.cum, target)
    lateral = -np.sin(yaw) * (tx - x) + np.cos(yaw) * (ty - y)
    command = np.zeros(4, dtype=np.int64)
    command[0 if lateral >= 2.0 else (2 if lateral <= -2.0 else 1)] = 1
    return command

  def snapshot(self) -> FrameState:
    """The state at the current time (a 2 Hz frame)."""
    boxes, vels, names, tracks = [], [], [], []
    for v in self.vehicles:
      if v.is_ego:
        continue
      x, y, yaw = self._pose(v)
      boxes.append((x, y, v.height / 2.0, v.length, v.width, v.height, yaw))
      vels.append((v.v * np.cos(yaw), v.v * np.sin(yaw)))
      names.append("vehicle")
      tracks.append(v.track)
    for p in self.pedestrians:
      if p.stepout is not None:
        st = p.stepout
        x, y = st.base[0] + p.u * st.normal[0], st.base[1] + p.u * st.normal[1]
        yaw = float(np.arctan2(st.normal[1], st.normal[0]) + (0.0 if p.direction > 0 else np.pi))
        walking = self.t >= p.t0 and p.direction * (st.u1 - p.u) > 0.0
        speed = p.speed if walking else 0.0
      elif p.path is not None:
        x, y, yaw = geo.pose_at(p.path, p.cum, p.s)
        yaw = yaw if p.direction > 0 else yaw + np.pi
        speed = p.speed
      else:
        cw = self.world.crosswalks[p.crosswalk]
        along = np.array([cw.axis[1], -cw.axis[0]])
        pos = cw.center + p.u * cw.axis + p.jitter * along
        x, y = float(pos[0]), float(pos[1])
        yaw = float(np.arctan2(cw.axis[1], cw.axis[0]) + (0.0 if p.direction > 0 else np.pi))
        speed = p.speed if p.crossing else 0.0
      boxes.append((x, y, p.height / 2.0, 0.6, 0.6, p.height, float(principal_value(yaw))))
      vels.append((speed * np.cos(yaw), speed * np.sin(yaw)))
      names.append("pedestrian")
      tracks.append(p.track)
    for track, name, x, y, yaw, length, width, height in self.statics:
      boxes.append((x, y, height / 2.0, length, width, height, yaw))
      vels.append((0.0, 0.0))
      names.append(name)
      tracks.append(track)
    ego = self.ego
    pose = self._pose(ego)
    e = self.world.elements[ego.route[ego.idx]]
    kappa = geo.curvature_at(e.centerline, e.cum, ego.s)
    stretch = 1.0
    if self.swerves:
      wobble = self.wobble or EgoWobble(0.0, (), (), ())
      extra = swerve_offset(self.swerves, ego.odometer)
      pose, stretch, kappa = wobble.shift(pose, kappa, ego.odometer, extra)
    elif self.wobble is not None:
      pose, stretch, kappa = self.wobble.shift(pose, kappa, ego.odometer)
    ego_speed = ego.v * stretch
    lights = np.array(
      [(f, self.world.light_state(f, self.t)) for f in self.world.light_connectors()],
      dtype=np.int64,
    ).reshape(-1, 2)
    return FrameState(
      time_s=round(self.t - self.t_first, 6),
      ego=pose,
      ego_speed=ego_speed,
      ego_accel=(ego.a * stretch, ego_speed * ego_speed * kappa),
      ego_yaw_rate=ego_speed * kappa,
      ego_element=ego.route[ego.idx],
      boxes=np.array(boxes, dtype=np.float64).reshape(-1, 7),
      velocities=np.array(vels, dtype=np.float64).reshape(-1, 2),
      names=np.array(names),
      tracks=np.array(tracks),
      lights=lights,
      command=self._ego_command(),
      ego_odometer=float(ego.odometer),
    )


def simulate(
  world: World,
  rng: np.random.Generator,
  config: TrafficConfig,
  num_frames: int,
  time_offset_s: float,
  wobble: EgoWobble | None = None,
  staging: Staging | None = None,
) -> Trace:
  """Simulates one log and samples it at 2 Hz.

  Args:
    world: the road network.
    rng: the log's random generator.
    config: traffic density and events.
    num_frames: number of 2 Hz frames.
    time_offset_s: world clock at the first frame.
    wobble: the logged ego's offset from its lane centre (None: exactly on it).
    staging: a staged event (None: the random traffic only).

  Returns:
    The trace: per-frame states and the ego route's roadblock ids.
  """
  duration = (num_frames - 1) * DT * STEPS_PER_FRAME
  sim = Simulation(world, rng, config, time_offset_s, duration, wobble, staging)
  for _ in range(int(round(config.warmup_s / DT))):
    sim.step()
  first_idx = sim.ego.idx
  frames = []
  for k in range(num_frames):
    if k:
      for _ in range(STEPS_PER_FRAME):
        sim.step()
    frames.append(sim.snapshot())
  ego = sim.ego
  # The route covers the log and the few elements after it (NAVSIM scenes look 4 s ahead).
  ahead, j = 0.0, ego.idx
  while ahead < 80.0 and j < len(ego.route) - 1:
    j += 1
    ahead += world.elements[ego.route[j]].length
  route = ego.route[first_idx : j + 1]
  roadblocks = []
  for f in route:
    g = world.elements[f].group_fid
    if not roadblocks or roadblocks[-1] != g:
      roadblocks.append(g)
  return Trace(
    frames=frames,
    route_roadblocks=roadblocks,
    ego_route=list(route),
    staged_tracks=sim.staged_tracks,
    staged_statics=sim.staged_statics,
  )


__all__ = [
  "GREEN",
  "HARD",
  "NORMAL",
  "RED",
  "YELLOW",
  "EgoSwerve",
  "EgoWobble",
  "FrameState",
  "StagedPedestrian",
  "StagedVehicle",
  "Staging",
  "Trace",
  "simulate",
  "swerve_offset",
]


def ego_polygon(pose):
  """The ego's box (NAVSIM's Pacifica dimensions) at a rear-axle pose (x, y, yaw): a polygon."""
  x, y, yaw = pose
  d = EGO_REAR_AXLE_TO_CENTER
  return geo.box_polygons(x + np.cos(yaw) * d, y + np.sin(yaw) * d, yaw, EGO_LENGTH, EGO_WIDTH)
