"""Generates the synthetic world's OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT and split files.

Layout written under `out`:

```
maps/nuplan-maps-v1.0.json, maps/<location>/<version>/map.gpkg            (all 4 locations)
openscene/navsim_logs/{synthetic_train,synthetic_test,synthetic_hard}/<log>.pkl
openscene/sensor_blobs/<data_split>/<log>/<CAM>/<token>.jpg                 (8 cameras)
openscene/sensor_blobs/<data_split>/<log>/MergedPointCloud/<token>.pcd      (LiDAR)
openscene/synthetic_hard_two_stage/{openscene_meta_datas/<log>.pkl,
                                    sensor_blobs/<log>/{<CAM>/*.jpg, MergedPointCloud/*.pcd},
                                    synthetic_scene_pickles/<17-hex>.pkl,
                                    synthetic_scenes_attributes.csv}
splits/<name>.yaml, splits/scene_filter/<name>.yaml                         (NAVSIM's format)
openscene/scenario_labels.json                   (only with `scenarios`: token -> family)
```

Every frame NAVSIM may load, stage 1 or stage 2, history or future, has its 8 camera images and
its point cloud on disk. A stage-2 scene has 4 history and STAGE2_FUTURE future frames: NAVSIM's
metric cache reads the tracked objects of every 0.5 s frame of the 4 s proposal horizon (8
frames, v2), and 10 frames also cover v1.1's 5 s observation (the 1 s TTC extension). Logs of the
hard split are therefore at least `hard_log_frames(groups_per_log)` long.

The split files are mirrored under `openscene/splits/` so that `${OPENSCENE_DATA_ROOT}/splits`
finds them too. Everything is a function of the seed: the same seed gives the same bytes.

With `scenarios` (`--scenarios`), the logs of each split take the families in turn (see
`scenarios`); a family log draws its traffic and tokens from streams of its own, so `default`
logs are the bytes the plain world has. Without it nothing changes and no labels are written.
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import io
import shutil
import time
from pathlib import Path

import numpy as np
import shapely

from drivefuture_jax.data.synthetic import geometry as geo
from drivefuture_jax.data.synthetic import scenarios as scn
from drivefuture_jax.data.synthetic import traffic, violations, writers
from drivefuture_jax.data.synthetic.lidar import LidarScanner, encode_pcd
from drivefuture_jax.data.synthetic.render import Renderer, encode_jpeg
from drivefuture_jax.data.synthetic.world import LOCATIONS, World, build_world
from drivefuture_jax.geometry import principal_value

TRAIN, TEST, HARD = "synthetic_train", "synthetic_test", "synthetic_hard"
TWO_STAGE = "synthetic_hard_two_stage"
FRAMES_PER_SCENE = 40  # frames that share a nuPlan-style scene token (20 s)
BASE_TIMESTAMP_US = 1_630_000_000_000_000
STAGE1_FUTURE = 8  # navhard_two_stage's num_future_frames
STAGE2_FUTURE = 10  # future frames of a stage-2 scene: 4 s proposal horizon + 1 s TTC extension
STAGE2_RAMP = 4  # frames before the stage-1 endpoint over which the perturbation grows
STAGE2_DECAY = 4  # frames after the endpoint over which it decays back to the log
PLAUSIBLE_TRIES = 20  # perturbation draws per stage-2 pair before shrinking one to the log
MIN_STAGE1_INDEX = 4  # the (now, prev) stage-1 scenes need 4 history frames before `prev`
MIN_HARD_FRAMES = MIN_STAGE1_INDEX + STAGE1_FUTURE + STAGE2_FUTURE + 1


@dataclasses.dataclass(frozen=True)
class LogPlan:
  """What one log is: its index, split, location and traffic profile."""

  index: int
  data_split: str
  location: str
  hard: bool


@dataclasses.dataclass(frozen=True)
class LogResult:
  """What writing one log produced (for the split files and the summary)."""

  log_name: str
  data_split: str
  tokens: tuple
  images: int
  groups: tuple  # (orig, prev, ((syn_now, syn_prev), ...)) for hard logs
  synthetic_rows: tuple
  seconds: float
  scenario: dict | None = None  # the family, its event and labelled tokens (with scenarios)


def plan_logs(num_logs: int, num_hard_logs: int, num_test_logs: int | None = None) -> list[LogPlan]:
  """Assigns logs to splits and locations.

  Args:
    num_logs: train + test logs; a quarter (at least one when num_logs >= 2) is test.
    num_hard_logs: additional logs with dense, eventful traffic for the two-stage hard split.
    num_test_logs: how many of `num_logs` are test logs instead (up to all of them).

  Returns:
    One plan per log, locations round-robin over NAVSIM's four.
  """
  if num_logs < 1 or num_hard_logs < 0:
    raise ValueError(f"--logs must be >= 1 and --hard-logs >= 0, got {num_logs}, {num_hard_logs}")
  if num_test_logs is not None and not 0 <= num_test_logs <= num_logs:
    raise ValueError(f"--test-logs must be in 0..--logs ({num_logs}), got {num_test_logs}")
  n_test = max(1, round(num_logs / 4)) if num_logs >= 2 else 0
  n_test = n_test if num_test_logs is None else num_test_logs
  plans = []
  for i in range(num_logs + num_hard_logs):
    split = TRAIN if i < num_logs - n_test else (TEST if i < num_logs else HARD)
    loc = LOCATIONS[i % len(LOCATIONS)].name
    plans.append(LogPlan(i, split, loc, split == HARD))
  return plans


def hard_log_frames(groups_per_log: int) -> int:
  """The fewest frames of a hard log.

  Args:
    groups_per_log: stage-1 scenes with stage-2 scenes in the log.

  Returns:
    Frames for that many stage-1 scenes 2 frames apart (so no (now, prev) token is in two
    groups), each with its 4 history, its stage-1 future and its stage-2 scenes' futures.
  """
  return MIN_HARD_FRAMES + 2 * max(0, groups_per_log - 1)


def log_name_of(seed: int, plan: LogPlan, num_frames: int) -> str:
  """nuPlan-style log name (date, vehicle, first and last frame)."""
  day = 1 + plan.index % 28
  return (
    f"2031.{1 + seed % 12:02d}.{day:02d}.{8 + plan.index % 10:02d}.00.00_syn-{seed % 100:02d}"
    f"_{plan.index:05d}_{num_frames:05d}"
  )


_WORLDS: dict = {}
_RENDERERS: dict = {}
_SCANNERS: dict = {}


def _world(seed: int, location: str) -> World:
  key = (seed, location)
  if key not in _WORLDS:
    loc = next(x for x in LOCATIONS if x.name == location)
    _WORLDS[key] = build_world(loc, seed)
  return _WORLDS[key]


def _renderer(seed: int, location: str, size: tuple) -> Renderer:
  key = (seed, location, size)
  if key not in _RENDERERS:
    _RENDERERS[key] = Renderer(_world(seed, location), *size)
  return _RENDERERS[key]


def _scanner(seed: int, location: str, size: tuple) -> LidarScanner:
  key = (seed, location, size)
  if key not in _SCANNERS:
    r = _renderer(seed, location, size)
    _SCANNERS[key] = LidarScanner(r.world, r.labels, (r.xmin, r.ymax, r.res))
  return _SCANNERS[key]


def _write_sensors(
  renderer: Renderer,
  scanner: LidarScanner,
  folder: Path,
  log_name: str,
  token: str,
  state,
  pose,
) -> int:
  """Writes the 8 camera images and the point cloud of one frame; returns the image count.

  Paths are the ones `writers.openscene_frame` / `writers.camera_dict` record:
  `<folder>/<log>/<CAM>/<token>.jpg` and `<folder>/<log>/MergedPointCloud/<token>.pcd`.
  """
  images = renderer.render(pose, state.boxes, state.names, state.tracks, state.lights)
  for cam, img in zip(renderer.cams, images, strict=True):
    path = folder / log_name / cam.name / f"{token}.jpg"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_jpeg(img))
  path = folder / log_name / writers.LIDAR_FOLDER / f"{token}.pcd"
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(encode_pcd(scanner.scan(pose, state.boxes, state.names, token)))
  return len(images)


def _ego_status(frame: dict, pose) -> dict:
  dyn = frame["ego_dynamic_state"]
  return {
    "ego_pose": np.array(pose, dtype=np.float64),
    "ego_velocity": np.array(dyn[:2], dtype=np.float32),
    "ego_acceleration": np.array(dyn[2:], dtype=np.float32),
    "driving_command": np.array(frame["driving_command"]),
    "in_global_frame": True,
  }


def _stage2_frame(frame: dict, pose, token: str, log_name: str, cams: list, anns: dict) -> dict:
  """One frame of a stage-2 scene pickle (`Scene.save_to_disk` layout), every sensor listed."""
  return {
    "token": token,
    "timestamp": frame["timestamp"],
    "roadblock_ids": list(frame["roadblock_ids"]),
    "traffic_lights": list(frame["traffic_lights"]),
    "annotations": {
      "boxes": anns["gt_boxes"],
      "names": list(anns["gt_names"]),
      "velocity_3d": anns["gt_velocity_3d"],
      "instance_tokens": anns["instance_tokens"],
      "track_tokens": anns["track_tokens"],
    },
    "ego_status": _ego_status(frame, pose),
    "lidar_path": writers.lidar_path(log_name, token),
    "camera_dict": writers.camera_dict(cams, log_name, token, lower=True),
  }


@dataclasses.dataclass(frozen=True)
class _LogPath:
  """The logged ego path of a log, parametrised by arc length.

  Attributes:
    cum: (F,) arc length of the ego at each frame.
    knots: (K,) strictly increasing arc lengths (frames where the ego stood still dropped).
    xyyaw: (K, 3) x, y and unwrapped yaw at the knots.
  """

  cum: np.ndarray
  knots: np.ndarray
  xyyaw: np.ndarray

  @classmethod
  def of(cls, frames: list) -> _LogPath:
    poses = np.array([_pose(f) for f in frames], dtype=np.float64)
    poses[:, 2] = np.unwrap(poses[:, 2])
    cum = geo.arc_length(poses[:, :2])
    keep = np.concatenate([[True], np.diff(cum) > 1e-6])
    return cls(cum, cum[keep], poses[keep])

  def pose(self, s: float, dlat: float, dyaw: float) -> tuple:
    """Pose at arc length `s` on the path, shifted `dlat` to the left and turned by `dyaw`."""
    x, y, yaw = (float(np.interp(s, self.knots, self.xyyaw[:, k])) for k in range(3))
    return (x - np.sin(yaw) * dlat, y + np.cos(yaw) * dlat, float(principal_value(yaw + dyaw)))


def _pair_trajectory(frames: list, path: _LogPath, i: int, offset) -> dict:
  """Ego poses and speeds of one stage-2 pair around the stage-1 scene with current frame `i`.

  The perturbation `offset` = (longitudinal along the logged path, lateral, yaw) grows over the
  STAGE2_RAMP frames before the stage-1 endpoint `i + 8` (the planner drifting away from the
  log), is full at the endpoint and decays back to the log over the STAGE2_DECAY frames after
  it (the scene's future). Progress along the path never decreases (a stopped log ego makes the
  perturbed ego wait, not reverse), and speed and acceleration are those of that progress.

  Returns:
    Frame index -> ((x, y, yaw), speed, longitudinal acceleration), for the frames
    `i + 8 - STAGE2_RAMP` .. `i + 8 + STAGE2_FUTURE`.
  """
  end = i + STAGE1_FUTURE
  first, last = end - STAGE2_RAMP, end + STAGE2_FUTURE
  # One frame more on each side (where the log has it) for the speed differences.
  js = np.arange(first - 1, min(len(frames) - 1, last + 1) + 1)
  ramp = np.where(
    js <= end, (js - i) / STAGE1_FUTURE, np.maximum(0.0, 1.0 - (js - end) / STAGE2_DECAY)
  )
  s = np.clip(path.cum[js] + offset[0] * ramp, 0.0, path.cum[-1])
  s = np.maximum.accumulate(s)
  speed = np.gradient(s, 0.5)
  accel = np.gradient(speed, 0.5)
  out = {}
  for k, j in enumerate(js):
    if first <= j <= last:
      pose = path.pose(float(s[k]), offset[1] * ramp[k], offset[2] * ramp[k])
      out[int(j)] = (pose, float(speed[k]), float(np.clip(accel[k], -8.0, 8.0)))
  return out


def _plausible_pair(frames: list, states: list, path: _LogPath, i: int, drivable, rng) -> tuple:
  """A perturbation of one stage-2 pair whose every frame is a state a planner could reach.

  Offsets are drawn until the ego's footprint stays inside the drivable area and clear of every
  object box in all frames of the pair (an ego starting off-road or inside another car makes
  DAC or NC fail whatever is planned); after PLAUSIBLE_TRIES draws the last one is shrunk
  towards the log, which is plausible by construction.

  Returns:
    (offset, trajectory): (longitudinal, lateral, yaw) and `_pair_trajectory`'s mapping.
  """

  def plausible(trajectory: dict) -> bool:
    for j, (pose, _, _) in trajectory.items():
      footprint = traffic.ego_polygon(pose)
      if not drivable.contains(footprint):
        return False
      boxes = np.asarray(states[j].boxes).reshape(-1, 7)
      if (
        len(boxes)
        and shapely.intersects(footprint, geo.box_polygons(*boxes[:, [0, 1, 6, 3, 4]].T)).any()
      ):
        return False
    return True

  for _ in range(PLAUSIBLE_TRIES):
    offset = (
      float(rng.uniform(-2.5, 2.5)),
      float(rng.uniform(-1.2, 1.2)),
      float(rng.uniform(-0.12, 0.12)),
    )
    trajectory = _pair_trajectory(frames, path, i, offset)
    if plausible(trajectory):
      return offset, trajectory
  for scale in (0.5, 0.25):
    shrunk = tuple(scale * o for o in offset)
    trajectory = _pair_trajectory(frames, path, i, shrunk)
    if plausible(trajectory):
      return shrunk, trajectory
  return (0.0, 0.0, 0.0), _pair_trajectory(frames, path, i, (0.0, 0.0, 0.0))


def _two_stage(
  out: Path,
  world: World,
  renderer: Renderer,
  scanner: LidarScanner,
  log_name: str,
  frames: list,
  states: list,
  rng: np.random.Generator,
  groups_per_log: int,
  pairs_per_group: int,
):
  """Stage-2 scenes around plausible stage-1 endpoints of some stage-1 scenes of a log.

  Each (now, prev) pair is one perturbed ego trajectory whose frames are all rendered (8
  cameras, LiDAR): `now` has the endpoint `i + 8` as its current frame, `prev` the frame before;
  both have 4 history and STAGE2_FUTURE future frames, so NAVSIM can cache and score them.
  """
  root = out / "openscene" / TWO_STAGE
  n = len(frames)
  candidates = list(range(MIN_STAGE1_INDEX, n - STAGE1_FUTURE - STAGE2_FUTURE))
  if not candidates:
    return (), (), 0
  spread = sorted(
    {candidates[int(k)] for k in np.linspace(0, len(candidates) - 1, groups_per_log).round()}
  )
  picks = []  # 2 frames apart at least, so no stage-1 token is in two groups
  for i in spread:
    if not picks or i - picks[-1] >= 2:
      picks.append(i)
  path = _LogPath.of(frames)
  drivable = shapely.union_all(world.layers.layers["drivable_area"][0])
  shapely.prepare(drivable)
  groups, rows, meta_frames, images = [], [], [], 0
  for i in picks:
    pairs = []
    for _ in range(pairs_per_group):
      offset, trajectory = _plausible_pair(frames, states, path, i, drivable, rng)
      shared = {}  # frame index -> (token, pose, frame record)
      for j, (pose, speed, accel) in trajectory.items():
        token = rng.bytes(9).hex()[:17]
        state = dataclasses.replace(
          states[j], ego=pose, ego_speed=speed, ego_accel=(accel, states[j].ego_accel[1])
        )
        images += _write_sensors(
          renderer, scanner, root / "sensor_blobs", log_name, token, state, pose
        )
        meta = writers.openscene_frame(
          world=world,
          cams=renderer.cams,
          state=state,
          ego_pose=pose,
          token=token,
          frame_idx=j,
          timestamp=frames[j]["timestamp"],
          log_name=log_name,
          log_token=frames[j]["log_token"],
          scene_name=frames[j]["scene_name"],
          scene_token=token,
          roadblock_ids=frames[j]["roadblock_ids"],
          rng=rng,
        )
        meta_frames.append(meta)
        record = _stage2_frame(meta, pose, token, log_name, renderer.cams, meta["anns"])
        shared[j] = (token, pose, record)
      scene_tokens = []
      for now, initial in ((i + STAGE1_FUTURE, i), (i + STAGE1_FUTURE - 1, i - 1)):
        window = range(now - 3, now + STAGE2_FUTURE + 1)
        token = shared[now][0]
        scene = {
          "scene_metadata": {
            "log_name": log_name,
            "scene_token": token,
            "map_name": world.location.name,
            "initial_token": token,
            "num_history_frames": 4,
            "num_future_frames": STAGE2_FUTURE,
            "corresponding_original_scene": frames[now]["token"],
            "corresponding_original_initial_token": frames[initial]["token"],
          },
          "frames": [shared[j][2] for j in window],
          "extended_traffic_light_data": None,
          "extended_detections_tracks": None,
        }
        writers.write_pickle(root / "synthetic_scene_pickles" / f"{token}.pkl", scene)
        scene_tokens.append(token)
        rows.append(
          (
            token,
            log_name,
            frames[now]["token"],
            frames[initial]["token"],
            frames[now]["timestamp"],
            *(round(o, 4) for o in offset),
            "reactive",
          )
        )
      pairs.append(tuple(scene_tokens))
    groups.append((frames[i]["token"], frames[i - 1]["token"], tuple(pairs)))
  writers.write_pickle(root / "openscene_meta_datas" / f"{log_name}.pkl", meta_frames)
  return tuple(groups), tuple(rows), images


def _yaw(frame: dict) -> float:
  w, _, _, z = frame["ego2global_rotation"]
  return float(2.0 * np.arctan2(z, w))


def _pose(frame: dict) -> tuple:
  t = frame["ego2global_translation"]
  return (float(t[0]), float(t[1]), _yaw(frame))


def write_log(
  out: Path,
  seed: int,
  plan: LogPlan,
  num_frames: int,
  image_size: tuple,
  groups_per_log: int = 3,
  pairs_per_group: int = 3,
  scenario: str | None = None,
) -> LogResult:
  """Simulates, renders and writes one log (and its stage-2 scenes for a hard log).

  Args:
    out: output root.
    seed: generation seed.
    plan: which log.
    num_frames: 2 Hz frames in the log (a hard log has at least `hard_log_frames(groups)`, so
      that all its stage-2 scenes have their whole future).
    image_size: (width, height) of the camera images.
    groups_per_log: stage-1 scenes with stage-2 scenes (hard logs).
    pairs_per_group: stage-2 (now, prev) pairs per stage-1 scene.
    scenario: a family of `scenarios.NAMES` to stage (None: the plain world, no labels;
      "default": the plain world, labelled).

  Returns:
    The log's tokens, image count and two-stage groups.

  Raises:
    ValueError: a family could not be staged in `scenarios.TRIES` draws.
  """
  t0 = time.perf_counter()
  if plan.hard:
    num_frames = max(num_frames, hard_log_frames(groups_per_log))
  world = _world(seed, plan.location)
  renderer = _renderer(seed, plan.location, tuple(image_size))
  scanner = _scanner(seed, plan.location, tuple(image_size))
  rng = np.random.default_rng([seed, plan.index, 1])
  token_rng = np.random.default_rng([seed, plan.index, 2])
  config = traffic.HARD if plan.hard else traffic.NORMAL
  time_offset = float(rng.uniform(0.0, 600.0))
  # A stream of its own, so that the wobble leaves the traffic and the tokens as they were.
  wobble = traffic.EgoWobble.draw(np.random.default_rng([seed, plan.index, 3]))
  label = None
  if scenario in (None, scn.DEFAULT):
    trace = traffic.simulate(world, rng, config, num_frames, time_offset, wobble)
    if scenario is not None:
      label = {"family": scn.DEFAULT, "frames": [scn.FIRST_TOKEN, num_frames - scn.FUTURE_FRAMES]}
  else:
    family = scn.family_index(scenario)
    trace, event, label = _staged_trace(world, seed, plan, scenario, config, num_frames, wobble)
    time_offset = event.time_offset_s
    token_rng = np.random.default_rng([seed, plan.index, 2, family])
  log_name = log_name_of(seed, plan, num_frames)
  log_token = token_rng.bytes(8).hex()
  tokens = [token_rng.bytes(8).hex() for _ in range(num_frames)]
  scene_tokens = [token_rng.bytes(8).hex() for _ in range(0, num_frames, FRAMES_PER_SCENE)]
  start_us = BASE_TIMESTAMP_US + plan.index * 3_600_000_000 + int(time_offset * 1e6)
  frames, images = [], 0
  blobs = out / "openscene" / "sensor_blobs" / plan.data_split
  for k, state in enumerate(trace.frames):
    chunk = k // FRAMES_PER_SCENE
    frame = writers.openscene_frame(
      world=world,
      cams=renderer.cams,
      state=state,
      ego_pose=state.ego,
      token=tokens[k],
      frame_idx=k,
      timestamp=start_us + k * 500_000,
      log_name=log_name,
      log_token=log_token,
      scene_name=f"log-{plan.index:04d}-scene-{chunk:04d}",
      scene_token=scene_tokens[chunk],
      roadblock_ids=trace.route_roadblocks,
      rng=token_rng,
    )
    frame["sample_prev"] = tokens[k - 1] if k else None
    frame["sample_next"] = tokens[k + 1] if k + 1 < num_frames else None
    frames.append(frame)
    images += _write_sensors(renderer, scanner, blobs, log_name, tokens[k], state, state.ego)
  path = out / "openscene" / "navsim_logs" / plan.data_split / f"{log_name}.pkl"
  writers.write_pickle(path, frames)
  groups, rows = (), ()
  if plan.hard:
    groups, rows, n_img = _two_stage(
      out,
      world,
      renderer,
      scanner,
      log_name,
      frames,
      trace.frames,
      token_rng,
      groups_per_log,
      pairs_per_group,
    )
    images += n_img
  if label is not None:
    ks = label.pop("token_frames", None)
    if ks is None:
      lo, hi = label.pop("frames")
      ks = range(lo, hi)
    label = {"data_split": plan.data_split, **label, "tokens": [tokens[k] for k in ks]}
  return LogResult(
    log_name,
    plan.data_split,
    tuple(tokens),
    images,
    groups,
    rows,
    time.perf_counter() - t0,
    label,
  )


def _staged_trace(world, seed, plan, family, config, num_frames, wobble) -> tuple:
  """Stages a family until the simulated log shows its event (its own random streams).

  Returns:
    (trace, staged event, label: family, event frame, actors' tracks, the labelled frames).
  """
  reason = ""
  for attempt in range(scn.TRIES):
    rng = np.random.default_rng([seed, plan.index, 4, scn.family_index(family), attempt])
    try:
      event = scn.stage(family, world, rng, num_frames)
    except ValueError as e:  # no draw of this attempt fitted: the next attempt draws anew
      reason = str(e)
      continue
    trace = traffic.simulate(
      world, rng, config, num_frames, event.time_offset_s, wobble, event.staging
    )
    reason = scn.check(event, trace, world)
    if reason is None and family in scn.VIOLATIONS:
      hits = event.info.pop("violation_frames")
      label = {
        "family": family,
        "rule": violations.RULES[family],
        "event_frame": hits[0],
        "event_time_s": hits[0] * scn.FRAME_S,
        "violation_frames": hits,
        "tracks": [*trace.staged_tracks, *trace.staged_statics],
        "tries": attempt + 1,
        "location": plan.location,
        **event.info,  # token_frames: the tokens whose 4 s future holds a violation
      }
      return trace, event, label
    if reason is None:
      frames = scn.labelled_frames(event.event_frame, num_frames)
      label = {
        "family": family,
        "event_frame": event.event_frame,
        "event_time_s": event.event_frame * scn.FRAME_S,
        "tracks": list(trace.staged_tracks),
        "tries": attempt + 1,
        "location": plan.location,
        **event.info,
        "frames": [frames.start, frames.stop],
      }
      return trace, event, label
  raise ValueError(
    f"could not stage {family} in log {plan.index} ({plan.location}, seed {seed}) in "
    f"{scn.TRIES} draws (last: {reason}); try another --seed or fewer families"
  )


def assign_scenarios(plans: list[LogPlan], families: tuple, seed: int) -> list[tuple]:
  """The family of each log: each split's logs take the families in turn.

  A family log whose location has no place for its family (a merge, say) moves to the next
  location that has one.

  Args:
    plans: the logs (`plan_logs`).
    families: the mix (`scenarios.parse_scenarios`).
    seed: world seed.

  Returns:
    (plan, family) per log.

  Raises:
    ValueError: no location of this seed's worlds can stage a family.
  """
  rank: dict = {}
  out = []
  names = [loc.name for loc in LOCATIONS]
  for p in plans:
    k = rank.get(p.data_split, 0)
    rank[p.data_split] = k + 1
    family = families[k % len(families)]
    if family != scn.DEFAULT:
      start = names.index(p.location)
      order = names[start:] + names[:start]
      fits = [n for n in order if scn.can_stage(family, _world(seed, n))]
      if not fits:
        raise ValueError(f"no world of seed {seed} has a place for {family}; try another --seed")
      p = dataclasses.replace(p, location=fits[0])
    out.append((p, family))
  return out


def generate(
  out: str | Path,
  *,
  num_logs: int = 8,
  seed: int = 0,
  image_size: tuple = (480, 270),
  frames_per_log: int = 40,
  num_hard_logs: int | None = None,
  groups_per_log: int = 3,
  pairs_per_group: int = 3,
  workers: int = 1,
  scenarios: tuple | None = None,
  num_test_logs: int | None = None,
) -> dict:
  """Writes the whole synthetic world under `out`.

  Args:
    out: output root (maps/, openscene/, splits/ are created; earlier contents replaced).
    num_logs: train + test logs.
    seed: generation seed (same seed, same bytes).
    image_size: (width, height) of the camera images.
    frames_per_log: 2 Hz frames per log (at least 18 so that a 4 + 10 window fits; hard logs
      have at least `hard_log_frames(groups_per_log)`).
    num_hard_logs: logs of the hard two-stage split (default max(1, num_logs // 4)).
    groups_per_log: stage-1 scenes with stage-2 scenes per hard log.
    pairs_per_group: stage-2 (now, prev) pairs per stage-1 scene.
    workers: processes writing logs in parallel.
    scenarios: families to stage (`scenarios.parse_scenarios`), each split's logs taking them in
      turn, and `openscene/scenario_labels.json` written; None: the plain world.
    num_test_logs: test logs among `num_logs` (default a quarter, at least one).

  Returns:
    Summary: counts, seconds, frames per second, paths (and logs per family with scenarios).
  """
  if frames_per_log < 18:
    raise ValueError(
      f"--frames-per-log must be >= 18 (a 4 + 10 frame window), got {frames_per_log}"
    )
  t_start = time.perf_counter()
  out = Path(out)
  for sub in ("maps", "openscene", "splits"):
    if (out / sub).exists():
      shutil.rmtree(out / sub)
  hard = max(1, num_logs // 4) if num_hard_logs is None else num_hard_logs
  plans = plan_logs(num_logs, hard, num_test_logs)
  if scenarios:
    assigned = assign_scenarios(plans, tuple(scenarios), seed)
  else:
    assigned = [(p, None) for p in plans]
  worlds = [_world(seed, loc.name) for loc in LOCATIONS]
  writers.write_maps(worlds, out / "maps")
  args = [
    (out, seed, p, frames_per_log, tuple(image_size), groups_per_log, pairs_per_group, family)
    for p, family in assigned
  ]
  if workers > 1:
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
      results = list(pool.map(write_log, *zip(*args, strict=True)))
  else:
    results = [write_log(*a) for a in args]
  logs_of = {s: [r.log_name for r in results if r.data_split == s] for s in (TRAIN, TEST, HARD)}
  for splits_dir in (out / "splits", out / "openscene" / "splits"):
    for name in (TRAIN, TEST):
      writers.write_split(splits_dir, name, name, num_future_frames=10, log_names=logs_of[name])
    groups = [g for r in results for g in r.groups]
    mapping = [[o, p, [list(pair) for pair in pairs]] for o, p, pairs in groups]
    writers.write_split(
      splits_dir,
      TWO_STAGE,
      HARD,
      num_future_frames=STAGE1_FUTURE,
      log_names=logs_of[HARD],
      tokens=[t for o, p, _ in groups for t in (o, p)],
      synthetic_tokens=[t for _, _, pairs in groups for pair in pairs for t in pair],
      mapping=mapping,
    )
  rows = [row for r in results for row in r.synthetic_rows]
  csv_path = out / "openscene" / TWO_STAGE / "synthetic_scenes_attributes.csv"
  csv_path.parent.mkdir(parents=True, exist_ok=True)
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(
    [
      "token",
      "log_name",
      "corresponding_original_scene",
      "corresponding_original_initial_token",
      "timestamp",
      "longitudinal_offset_m",
      "lateral_offset_m",
      "yaw_offset_rad",
      "type",
    ]
  )
  w.writerows(rows)
  csv_path.write_text(buf.getvalue())
  extra = {}
  if scenarios:
    logs = {r.log_name: {k: v for k, v in r.scenario.items() if k != "tokens"} for r in results}
    tokens = {t: r.scenario["family"] for r in results for t in r.scenario["tokens"]}
    scn.write_labels(out / "openscene", tuple(scenarios), logs, tokens)
    extra["scenarios"] = {f: sum(v["family"] == f for v in logs.values()) for f in scenarios}
  seconds = time.perf_counter() - t_start
  n_frames = sum(len(r.tokens) for r in results)
  return {
    **extra,
    "out": str(out),
    "logs": {s: len(v) for s, v in logs_of.items()},
    "frames": n_frames,
    "stage2_scenes": len(rows),
    "images": sum(r.images for r in results),
    "image_size": tuple(image_size),
    "seconds": round(seconds, 2),
    "frames_per_second": round(n_frames / seconds, 2),
  }
