"""Differential check of our PDM score against NAVSIM's official code, token by token.

The official code runs in its own Python environment (NAVSIM pins numpy 1.x and nuPlan's devkit),
ours in this project's; the script is both halves:

  python tools/navsim_diff.py run --navsim-python /path/to/navsim-env/bin/python \\
      --navsim-v2 /path/to/navsim --navsim-v1 /path/to/navsim-v1.1 --out OUT --seeds 0,1,2

`run` (our environment) generates synthetic worlds in the real formats, writes trajectory sets
for every token (human, constant velocity, hard brake, lane offset, swerve, accelerate, seeded
random arcs), calls `official` in NAVSIM's environment (PYTHONPATH = the NAVSIM checkout) to
build NAVSIM's metric caches and score every set, scores the same sets with ours, and prints the
agreement per (token, sub-metric) and PDM-Closed's 4 s progress, for v2 one-stage (human filter
on and off), v1.1 and two-stage with reactive traffic. `official` imports only NAVSIM and its
dependencies; NAVSIM itself is never part of this project: install it yourself from its public
repositories (autonomousvision/navsim with motional/nuplan-devkit) and point the flags at it.

`--scenarios human_violations,all` stages scenario families in the worlds (the generator's
`--scenarios`; `--test-logs`, `--hard-logs` and `--frames-per-log` size them): in the
`human_violations` logs the recorded human breaks a rule, so that the human filter changes
something. The report says per sub-metric on how many tokens (and (token, set) pairs) the filter
changed a value, filter on against off, in NAVSIM's outputs and in ours: a table of 100 % is only
as good as the paths it went through.

`--keep-fixtures DIR` copies the worlds without sensor blobs (only the logs of the compared
splits and the maps they use), the trajectory sets and the official CSVs into DIR:
tests/metrics/pdm/test_navsim_fixtures.py holds our scorer to them without NAVSIM.

Equal means: every sub-score equal (within 1e-6 for EP, scores and EC), NaN equal to NaN.

`official` builds each scene's metric cache with a processor of its own. NAVSIM's caching script
runs one `MetricCacheProcessor` over all the scenes a worker gets (whole logs, then their stage-2
scenes), and its PDM-Closed planner keeps one `PDMObservation` whose collided objects are never
reset: a red light the ego stood within in one scene (`red_light_<connector id>`, the same token
in every scene of that map) or a track it overlapped is ignored as a lead in every later scene of
that worker, so PDM-Closed drives through that red light there. Which scenes that reaches depends
on NAVSIM's worker count; ours builds every scene as NAVSIM builds a worker's first, and so does
`official` (in a world whose human runs red lights, one processor for the whole split changed
PDM-Closed's trajectory on 3 of 48 two-stage scenes, the sub-scores on none).

Imports sit inside the functions on purpose: each half runs in an environment that lacks the
other half's packages (NAVSIM pins numpy 1.x; ours needs jax).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

CONTINUOUS = ("ego_progress", "score", "two_frame_extended_comfort")
TOLERANCE = 1e-6
# (name, NAVSIM version, split, human filter, traffic): the comparisons `run` makes.
CONFIGS = (
  ("v2_filter_on", "v2", "synthetic_test", "on", "log_replay"),
  ("v2_filter_off", "v2", "synthetic_test", "off", "log_replay"),
  ("v1", "v1", "synthetic_test", "off", "log_replay"),
  ("two_stage", "v2", "synthetic_hard_two_stage", "on", "reactive"),
  ("two_stage_filter_off", "v2", "synthetic_hard_two_stage", "off", "reactive"),
)
# (filter on, filter off): the pairs whose difference is the human filter's doing.
FILTER_PAIRS = (("v2_filter_on", "v2_filter_off"), ("two_stage", "two_stage_filter_off"))
SETS = (
  "human",
  "constant_velocity",
  "hard_brake",
  "lane_offset",
  "swerve",
  "accelerate",
  "random_arc",
)


# ----------------------------------------------------------------------------------------------
# Trajectory sets (our environment)


def _poses_from_motion(speed, yaw_rate, lateral=None):
  """(8, 3) local poses at 0.5 s from speed and yaw-rate profiles at 0.05 s (or a lateral path)."""
  import numpy as np

  dt = 0.05
  h = np.cumsum(yaw_rate) * dt
  x = np.cumsum(speed * np.cos(h)) * dt
  y = np.cumsum(speed * np.sin(h)) * dt
  if lateral is not None:
    y = lateral
    h = np.arctan2(np.gradient(y), np.maximum(np.gradient(x), 1e-6))
  return np.stack([x, y, h], -1)[9::10]


def trajectory_sets(scene, seed: int) -> dict:
  """{set name: (8, 3) local poses} for one scene."""
  import numpy as np

  v0 = float(np.hypot(*np.asarray(scene.current_frame.ego_velocity, dtype=np.float64)[:2]))
  t = np.arange(1, 81) * 0.05
  zero = np.zeros_like(t)
  out = {}
  try:
    out["human"] = scene.future_trajectory(8)
  except ValueError:
    out["human"] = _poses_from_motion(np.full_like(t, v0), zero)
  out["constant_velocity"] = _poses_from_motion(np.full_like(t, v0), zero)
  out["hard_brake"] = _poses_from_motion(np.maximum(v0 - 5.0 * t, 0.0), zero)
  cv_x = np.cumsum(np.full_like(t, max(v0, 3.0))) * 0.05
  out["lane_offset"] = _poses_from_motion(
    np.full_like(t, max(v0, 3.0)), zero, lateral=3.5 * np.clip(t / 3.0, 0, 1) ** 2
  )
  out["swerve"] = _poses_from_motion(
    np.full_like(t, max(v0, 3.0)), zero, lateral=1.5 * np.sin(np.pi * t / 2.0)
  )
  out["accelerate"] = _poses_from_motion(v0 + 2.0 * t, zero)
  rng = np.random.default_rng([seed, int(scene.token[:8], 16)])
  accel, curvature = rng.uniform(-3.0, 2.0), rng.uniform(-0.06, 0.06)
  speed = np.maximum(v0 + accel * t, 0.0)
  out["random_arc"] = _poses_from_motion(speed, speed * curvature)
  del cv_x
  return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def write_sets(world: Path, split: str, out: Path, seed: int, names=SETS) -> int:
  """Writes out/<set>.json ({token: poses}) for every token of a split; returns the count."""
  from drivefuture_jax.data.paths import NavsimPaths
  from drivefuture_jax.data.splits import resolve_split

  paths = NavsimPaths(openscene_data_root=world / "openscene", nuplan_maps_root=world / "maps")
  resolved = resolve_split(world / "openscene" / "splits" / f"{split}.yaml", paths)
  loader = resolved.scene_loader(paths, sensors=False)
  sets = {name: {} for name in names}
  for token in loader.tokens:
    for name, poses in trajectory_sets(loader.get_scene(token), seed).items():
      if name in sets:
        sets[name][token] = poses.tolist()
  out.mkdir(parents=True, exist_ok=True)
  for name, preds in sets.items():
    (out / f"{name}.json").write_text(json.dumps(preds))
  return len(loader.tokens)


# ----------------------------------------------------------------------------------------------
# Official half (NAVSIM's environment: imports nothing of ours)


def _official_scorer(version: str, human_filter: str, sampling):
  from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import (
    PDMScorer,
    PDMScorerConfig,
  )

  if version == "v1":  # default_scoring_parameters.yaml of v1.1
    cfg = PDMScorerConfig(
      progress_weight=5.0,
      ttc_weight=5.0,
      comfortable_weight=2.0,
      driving_direction_weight=0.0,
      driving_direction_horizon=1.0,
      driving_direction_compliance_threshold=2.0,
      driving_direction_violation_threshold=6.0,
      stopped_speed_threshold=5e-03,
      progress_distance_threshold=5.0,
    )
  else:  # pdm_scoring/scorer/pdm_scorer.yaml of v2
    cfg = PDMScorerConfig(
      progress_weight=5.0,
      ttc_weight=5.0,
      lane_keeping_weight=2.0,
      history_comfort_weight=2.0,
      two_frame_extended_comfort_weight=2.0,
      driving_direction_horizon=1.0,
      driving_direction_compliance_threshold=2.0,
      driving_direction_violation_threshold=6.0,
      stopped_speed_threshold=5e-03,
      future_collision_horizon_window=1.0,
      progress_distance_threshold=5.0,
      lane_keeping_deviation_limit=0.5,
      lane_keeping_horizon_window=2.0,
      human_penalty_filter=human_filter == "on",
    )
  return PDMScorer(sampling, cfg)


def _official_traffic(traffic: str, sampling):
  if traffic == "log_replay":
    from navsim.traffic_agents_policies.log_replay_traffic_agents import LogReplayTrafficAgents

    return LogReplayTrafficAgents(sampling)
  from navsim.planning.simulation.observation.navsim_idm_agents import NavsimIDMAgents
  from navsim.traffic_agents_policies.navsim_IDM_traffic_agents import NavsimIDMTrafficAgents

  # traffic_agents_policy/navsim_IDM_traffic_agents.yaml
  return NavsimIDMTrafficAgents(
    sampling,
    NavsimIDMAgents(
      target_velocity=10,
      min_gap_to_lead_agent=1.0,
      headway_time=1.5,
      accel_max=1.0,
      decel_max=2.0,
      open_loop_detections_types=[],
      minimum_path_length=20,
      planned_trajectory_samples=None,
      planned_trajectory_sample_interval=None,
      radius=100,
      add_open_loop_parked_vehicles=True,
      idm_snap_threshold=3.0,
    ),
  )


def official(args) -> int:
  """Builds NAVSIM's metric caches for a split of a world and scores every trajectory set."""
  import dataclasses
  import lzma
  import pickle

  import numpy as np
  import pandas as pd
  import yaml
  from navsim.common.dataclasses import Scene, SceneFilter, SensorConfig, Trajectory
  from navsim.evaluate.pdm_score import get_trajectory_as_array, pdm_score
  from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor
  from navsim.planning.scenario_builder.navsim_scenario import NavSimScenario
  from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import (
    PDMSimulator,
  )
  from nuplan.common.actor_state.state_representation import StateSE2
  from nuplan.common.geometry.convert import relative_to_absolute_poses
  from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

  root = Path(os.environ["OPENSCENE_DATA_ROOT"])
  maps = os.environ["NUPLAN_MAPS_ROOT"]
  split_file = yaml.safe_load((root / "splits" / f"{args.split}.yaml").read_text())
  data_split = split_file["data_split"]
  raw_filter = yaml.safe_load((root / "splits" / "scene_filter" / f"{args.split}.yaml").read_text())
  known = {f.name for f in dataclasses.fields(SceneFilter)}
  scene_filter = SceneFilter(**{k: v for k, v in raw_filter.items() if k in known})
  sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
  out = Path(args.out)
  cache_dir = out.parent / f"{out.name.split('_')[0]}_metric_cache_{args.version}_{args.split}"
  cache_dir.mkdir(parents=True, exist_ok=True)

  from navsim.common.dataloader import SceneLoader

  if args.version == "v1":
    loader = SceneLoader(
      data_path=root / "navsim_logs" / data_split,
      sensor_blobs_path=root / "sensor_blobs" / data_split,
      scene_filter=scene_filter,
      sensor_config=SensorConfig.build_no_sensors(),
    )

    def new_processor():
      return MetricCacheProcessor(cache_path=str(cache_dir), force_feature_computation=True)

    synthetic = {}
  else:
    two_stage = split_file.get("two_stage_folder") or args.split
    loader = SceneLoader(
      data_path=root / "navsim_logs" / data_split,
      original_sensor_path=root / "sensor_blobs" / data_split,
      synthetic_sensor_path=root / two_stage / "sensor_blobs",
      synthetic_scenes_path=root / two_stage / "synthetic_scene_pickles",
      scene_filter=scene_filter,
      sensor_config=SensorConfig.build_no_sensors(),
    )

    def new_processor():
      return MetricCacheProcessor(
        cache_path=str(cache_dir), force_feature_computation=True, proposal_sampling=sampling
      )

    synthetic = loader.synthetic_scenes if scene_filter.include_synthetic_scenes else {}

  caches, failures, pdm_closed = {}, {}, {}
  built = 0
  # Configurations of one version and split share the caches (index: token -> cache file).
  index_file = cache_dir / "index.json"
  index = json.loads(index_file.read_text()) if index_file.exists() else {}
  t0 = time.perf_counter()
  for token in loader.tokens:
    try:
      if token in index:
        with lzma.open(index[token], "rb") as f:
          caches[token] = mc = pickle.load(f)
        pdm_closed[token] = get_trajectory_as_array(
          mc.trajectory, sampling, mc.ego_state.time_point
        )[:, :3]
        continue
      if token in synthetic:
        scene = Scene.load_from_disk(synthetic[token][0], None, SensorConfig.build_no_sensors())
      else:
        scene = Scene.from_scene_dict_list(
          loader.scene_frames_dicts[token],
          None,
          num_history_frames=scene_filter.num_history_frames,
          num_future_frames=scene_filter.num_future_frames,
          sensor_config=SensorConfig.build_no_sensors(),
        )
      scenario = NavSimScenario(scene, map_root=maps, map_version="nuplan-maps-v1.0")
      # A processor per scene: NAVSIM's PDM-Closed never resets its observation's collided
      # objects, so one processor carries them from scene to scene (see the module docstring).
      processor = new_processor()
      entry = processor.compute_metric_cache(scenario) if args.version == "v1" else None
      if entry is None:
        entry = processor.compute_and_save_metric_cache(scenario)
      with lzma.open(entry.file_name, "rb") as f:
        mc = pickle.load(f)
      caches[token] = mc
      index[token] = str(entry.file_name)
      built += 1
      pdm_closed[token] = get_trajectory_as_array(mc.trajectory, sampling, mc.ego_state.time_point)[
        :, :3
      ]
    except Exception as e:  # noqa: BLE001 (reported per token, as NAVSIM's scripts do)
      failures[token] = f"{type(e).__name__}: {e}"
  cache_s = time.perf_counter() - t0
  index_file.write_text(json.dumps(index))
  np.savez(out / f"pdm_closed_{args.name}.npz", **pdm_closed)

  simulator = PDMSimulator(sampling)
  scorer = _official_scorer(args.version, args.human_filter, sampling)
  policy = None if args.version == "v1" else _official_traffic(args.traffic, sampling)
  score_s, scored = 0.0, 0
  for set_file in sorted(Path(args.sets).glob("*.json")):
    preds = json.loads(set_file.read_text())
    rows = []
    for token, mc in caches.items():
      if token not in preds:
        continue
      traj = Trajectory(
        np.asarray(preds[token]), TrajectorySampling(time_horizon=4, interval_length=0.5)
      )
      t1 = time.perf_counter()
      try:
        if args.version == "v1":
          row = pd.DataFrame([dataclasses.asdict(pdm_score(mc, traj, sampling, simulator, scorer))])
        else:
          row, states = pdm_score(mc, traj, sampling, simulator, scorer, policy)
          row["ego_simulated_states"] = [states]
          row["start_time"] = mc.timepoint.time_s
          row["log_name"] = mc.log_name
          row["frame_type"] = mc.scene_type
          end = relative_to_absolute_poses(mc.ego_state.rear_axle, [StateSE2(*traj.poses[-1, :3])])
          row["endpoint_x"], row["endpoint_y"] = end[0].x, end[0].y
          row["start_point_x"] = mc.ego_state.rear_axle.x
          row["start_point_y"] = mc.ego_state.rear_axle.y
        row["valid"] = True
      except Exception as e:  # noqa: BLE001
        failures[f"{set_file.stem}:{token}"] = f"{type(e).__name__}: {e}"
        continue
      score_s += time.perf_counter() - t1
      scored += 1
      row["token"] = token
      rows.append(row)
    if not rows:
      continue
    df = pd.concat(rows, ignore_index=True)
    if args.version != "v1":
      df = _official_final_scores(df, split_file, sampling, two_stage=args.traffic == "reactive")
    # Every scalar result column (sub-scores, EC, score); arrays and bookkeeping are left out.
    drop = {"ego_simulated_states", "weighted_metrics", "weighted_metrics_array", "valid",
            "log_name", "frame_type", "start_time", "endpoint_x", "endpoint_y",
            "start_point_x", "start_point_y", "weight", "multiplicative_metrics_prod"}  # fmt: skip
    keep = ["token"] + [c for c in df.columns if c not in drop and c != "token"]
    df[keep].to_csv(out / f"official_{args.name}_{set_file.stem}.csv", index=False)
  (out / f"official_{args.name}_meta.json").write_text(
    json.dumps(
      {
        "tokens": len(caches),
        "failures": failures,
        # NaN when the caches came from an earlier configuration of the same version and split.
        "cache_s_per_token": cache_s / built if built else float("nan"),
        "score_s_per_trajectory": score_s / max(scored, 1),
      },
      indent=1,
    )
  )
  print(f"official {args.name}: {len(caches)} caches, {scored} scored, {len(failures)} failures")
  return 0


def _official_final_scores(df, split_file, sampling, *, two_stage: bool):
  """EC pairing and the final score as NAVSIM's one-stage / two-stage scripts compute them."""
  if two_stage:
    from navsim.planning.script.run_pdm_score import compute_final_scores, create_scene_aggregators

    tokens = set(df["token"])
    mapping = {
      (orig, prev): [tuple(p) for p in pairs]
      for orig, prev, pairs in split_file["reactive_all_mapping"]
      if orig in tokens or prev in tokens
    }
  else:
    from navsim.planning.script.run_pdm_score_one_stage import (
      compute_final_scores,
      create_scene_aggregators,
      infer_start_adjacent_mapping,
    )

    mapping = infer_start_adjacent_mapping(df)
  df = create_scene_aggregators(mapping, df, sampling)
  return compute_final_scores(df)


# ----------------------------------------------------------------------------------------------
# Our half and the comparison


def ours(world: Path, split: str, version: str, human_filter: str, traffic: str, sets: Path, out):
  """Scores every set with our scorer; returns {set: {token: row}} and our PDM-Closed poses."""
  from drivefuture_jax.data.paths import NavsimPaths
  from drivefuture_jax.data.splits import resolve_split
  from drivefuture_jax.metrics.pdm import split_caches
  from drivefuture_jax.metrics.pdm.split_scoring import load_predictions, score_predictions

  paths = NavsimPaths.of_world(world, out / "exp")
  resolved = resolve_split(world / "openscene" / "splits" / f"{split}.yaml", paths)
  results = {}
  t0 = time.perf_counter()
  built = split_caches.build_metric_caches(
    resolved.scene_loader(paths, sensors=False), version=version, paths=paths, force=True,
    progress=False,
  )  # fmt: skip
  cache_s = (time.perf_counter() - t0) / max(built.built, 1)
  t0 = time.perf_counter()
  scored = 0
  for set_file in sorted(sets.glob("*.json")):
    folder = out / f"ours_{set_file.stem}"
    shutil.rmtree(folder, ignore_errors=True)
    score_predictions(
      resolved,
      load_predictions(set_file),
      metric="pdms" if version == "v1" else "epdms",
      output_dir=folder,
      paths=paths,
      human_filter="post_fix" if human_filter == "on" else "off",
      progress=False,
      traffic="reactive_idm" if traffic == "reactive" else "log_replay",
    )
    results[set_file.stem] = _read_csv(folder / "scores.csv")
    scored += len(results[set_file.stem])
  score_s = (time.perf_counter() - t0) / max(scored, 1)
  return results, _our_pdm_closed(out), (cache_s, score_s)


def _our_pdm_closed(work: Path) -> dict:
  """Our PDM-Closed trajectories of a work folder's caches, as NAVSIM samples them (41, 3)."""
  from drivefuture_jax.metrics.pdm import metric_cache, simulation

  poses = {}
  for f in (work / "exp").rglob("*.npz"):
    c = metric_cache.load_metric_cache(f)
    # NAVSIM's PDM-Closed as scored: at `get_trajectory_as_array`'s sample times.
    poses[c.token] = simulation.resample_reference(c.pdm_closed_poses, c.timestamp_us)
  return poses


def _read_csv(path: Path) -> dict:
  import csv

  rows = {}
  with open(path, newline="") as f:
    for r in csv.DictReader(f):
      rows[r["token"]] = r
  return rows


def _value(text):
  try:
    return float(text)
  except (TypeError, ValueError):
    return math.nan


def _equal(column: str, a: float, b: float) -> bool:
  if math.isnan(a) or math.isnan(b):
    return math.isnan(a) and math.isnan(b)
  tol = TOLERANCE if column in CONTINUOUS else 1e-9
  return abs(a - b) <= tol


def compare(official_rows: dict, our_rows: dict, columns) -> dict:
  """Per-column agreement of two {token: row} tables on their common tokens."""
  stats = {c: [0, 0] for c in columns}
  worst = {}
  missing = sorted(set(official_rows) ^ set(our_rows))
  for token in sorted(set(official_rows) & set(our_rows)):
    for c in columns:
      if c not in official_rows[token]:
        continue
      a, b = _value(official_rows[token][c]), _value(our_rows[token].get(c))
      stats[c][1] += 1
      if _equal(c, a, b):
        stats[c][0] += 1
      else:
        d = abs(a - b) if not (math.isnan(a) or math.isnan(b)) else math.inf
        if d > worst.get(c, (0.0, ""))[0]:
          worst[c] = (d, token)
  return {"stats": stats, "worst": worst, "missing": missing}


def _progress_gap(official_npz: Path, ours: dict) -> tuple[int, int, float]:
  """(equal within 1e-6 m, compared, max 4 s end-point distance) of PDM-Closed."""
  import numpy as np

  theirs = np.load(official_npz)
  n = same = 0
  worst = 0.0
  for token in theirs.files:
    if token not in ours:
      continue
    d = float(np.hypot(*(theirs[token][-1, :2] - ours[token][-1, :2])))
    n += 1
    same += d <= 1e-6
    worst = max(worst, d)
  return same, n, worst


def run(args) -> int:
  """Generates worlds, runs both halves, prints the agreement table."""
  from drivefuture_jax.data.synthetic.generator import generate
  from drivefuture_jax.data.synthetic.scenarios import parse_scenarios
  from drivefuture_jax.metrics.pdm.split_scoring import COLUMNS

  out = Path(args.out).resolve()
  out.mkdir(parents=True, exist_ok=True)
  configs = [c for c in CONFIGS if not args.configs or c[0] in args.configs.split(",")]
  set_names = tuple(s for s in SETS if not args.sets or s in args.sets.split(","))
  totals = {c[0]: {} for c in configs}
  gaps = {c[0]: [0, 0, 0.0] for c in configs}
  timings = {c[0]: [] for c in configs}
  changes = {}  # (filter pair, side) -> {column: [tokens changed, (token, set) pairs changed]}
  for seed in [int(s) for s in args.seeds.split(",")]:
    world = out / f"world_{seed}"
    if not (world / "openscene").is_dir():
      generate(
        world,
        num_logs=args.logs,
        seed=seed,
        image_size=(64, 36),
        workers=1,
        scenarios=parse_scenarios(args.scenarios),
        num_test_logs=args.test_logs,
        num_hard_logs=args.hard_logs,
        frames_per_log=args.frames_per_log,
        groups_per_log=args.two_stage_groups,
        pairs_per_group=args.two_stage_pairs,
      )
    for name, version, split, human_filter, traffic in configs:
      work = out / f"seed{seed}_{name}"
      sets = out / f"seed{seed}_sets_{split}"
      if not sets.is_dir():
        count = write_sets(world, split, sets, seed, set_names)
        print(f"seed {seed} {split}: {count} tokens x {len(set_names)} sets")
      work.mkdir(parents=True, exist_ok=True)
      env = dict(os.environ)
      env.update(
        OPENSCENE_DATA_ROOT=str(world / "openscene"),
        NUPLAN_MAPS_ROOT=str(world / "maps"),
        NUPLAN_MAP_VERSION="nuplan-maps-v1.0",
        PYTHONPATH=os.pathsep.join(
          [args.navsim_v1 if version == "v1" else args.navsim_v2]
          + ([args.navsim_pythonpath] if args.navsim_pythonpath else [])
        ),
      )
      meta = work / f"official_{name}_meta.json"
      if not meta.exists():
        cmd = [
          args.navsim_python,
          str(Path(__file__).resolve()),
          "official",
          "--split", split,
          "--version", version,
          "--human-filter", human_filter,
          "--traffic", traffic,
          "--sets", str(sets),
          "--out", str(work),
          "--name", name,
        ]  # fmt: skip
        subprocess.run(cmd, env=env, check=True)
      timing_file = work / "ours_timing.json"
      if args.reuse_ours and timing_file.exists():
        our_rows = {f.name[5:]: _read_csv(f / "scores.csv") for f in work.glob("ours_*/")}
        our_poses = _our_pdm_closed(work)
        our_t = tuple(json.loads(timing_file.read_text()))
      else:
        our_rows, our_poses, our_t = ours(world, split, version, human_filter, traffic, sets, work)
        timing_file.write_text(json.dumps(our_t))
      info = json.loads(meta.read_text())
      timings[name].append((info["cache_s_per_token"], info["score_s_per_trajectory"], *our_t))
      if info["failures"]:
        shown = dict(list(info["failures"].items())[:3])
        print(f"seed {seed} {name}: {len(info['failures'])} official failures, e.g. {shown}")
      columns = COLUMNS[version]
      for set_name, rows in our_rows.items():
        official_csv = work / f"official_{name}_{set_name}.csv"
        if not official_csv.exists():
          continue
        result = compare(_read_csv(official_csv), rows, columns)
        bucket = totals[name].setdefault(set_name, {c: [0, 0] for c in columns})
        for c, (ok, n) in result["stats"].items():
          bucket[c][0] += ok
          bucket[c][1] += n
        for c, (d, token) in result["worst"].items():
          print(f"seed {seed} {name} {set_name} {c}: differs, worst {d:.3g} at {token}")
        if result["missing"]:
          print(f"seed {seed} {name} {set_name}: tokens on one side only: {result['missing'][:5]}")
      same, n, worst = _progress_gap(work / f"pdm_closed_{name}.npz", our_poses)
      gaps[name][0] += same
      gaps[name][1] += n
      gaps[name][2] = max(gaps[name][2], worst)
      if args.keep_fixtures:
        _keep_fixture(Path(args.keep_fixtures), world, sets, work, seed, name, split)
    names = {c[0] for c in configs}
    for on, off in FILTER_PAIRS:
      if on not in names or off not in names:
        continue
      sides = (("NAVSIM", "official_{name}_{set}.csv"), ("ours", "ours_{set}/scores.csv"))
      for side, pattern in sides:
        counts = filter_changes(
          out / f"seed{seed}_{on}", out / f"seed{seed}_{off}", on, off, pattern
        )
        bucket = changes.setdefault((on, off, side), {c: [0, 0] for c in _filtered_columns()})
        for c, (tokens, pairs) in counts.items():
          bucket[c][0] += tokens
          bucket[c][1] += pairs
  print(report(totals, gaps, timings))
  if changes:
    print()
    print(filter_report(changes))
  return 0


def _filtered_columns() -> tuple[str, ...]:
  """The columns NAVSIM's filter may set to 1 (EC is not filtered), and the score that follows."""
  from drivefuture_jax.metrics.pdm.scorer import FILTERED_COLUMNS

  return (*FILTERED_COLUMNS, "score")


def filter_changes(work_on: Path, work_off: Path, on: str, off: str, pattern: str) -> dict:
  """{column: (tokens, (token, set) pairs)} whose value differs between filter on and off.

  Args:
    work_on: the work folder of the filter-on configuration.
    work_off: that of the filter-off configuration.
    on: its name.
    off: the filter-off configuration's name.
    pattern: where a set's CSV is ("official_{name}_{set}.csv" or "ours_{set}/scores.csv").
  """
  columns = _filtered_columns()
  out = {c: [set(), 0] for c in columns}
  for set_name in SETS:
    a = work_on / pattern.format(name=on, set=set_name)
    b = work_off / pattern.format(name=off, set=set_name)
    if not (a.exists() and b.exists()):
      continue
    rows_on, rows_off = _read_csv(a), _read_csv(b)
    for token in sorted(set(rows_on) & set(rows_off)):
      for c in columns:
        if c not in rows_on[token]:
          continue
        x, y = _value(rows_on[token][c]), _value(rows_off[token].get(c))
        if not _equal(c, x, y):
          out[c][0].add(token)
          out[c][1] += 1
  return {c: (len(tokens), pairs) for c, (tokens, pairs) in out.items()}


def filter_report(changes: dict) -> str:
  """Markdown table: per filtered column, tokens and (token, set) pairs the filter changed."""
  keys = list(changes)
  head = " | ".join(f"{on} vs {off}, {side}: tokens / pairs" for on, off, side in keys)
  lines = [
    "Human filter: values that differ between filter on and off",
    "",
    f"| column | {head} |",
    "|---|" + "---|" * len(keys),
  ]
  for c in _filtered_columns():
    cells = " | ".join(f"{changes[k][c][0]} / {changes[k][c][1]}" for k in keys)
    lines.append(f"| {c} | {cells} |")
  return "\n".join(lines)


def report(totals, gaps, timings) -> str:
  """Markdown agreement table."""
  lines = [
    "| comparison | trajectory set | tokens | pairs equal | differing columns |",
    "|---|---|---|---|---|",
  ]
  for name, per_set in totals.items():
    for set_name, cols in per_set.items():
      ok = sum(v[0] for v in cols.values())
      n = sum(v[1] for v in cols.values())
      tokens = max((v[1] for v in cols.values()), default=0)
      bad = ", ".join(f"{c} {v[1] - v[0]}" for c, v in cols.items() if v[0] < v[1]) or "-"
      lines.append(
        f"| {name} | {set_name} | {tokens} | {ok}/{n} ({100 * ok / max(n, 1):.2f}%) | {bad} |"
      )
  lines += [
    "",
    "| comparison | PDM-Closed 4 s end point equal (1e-6 m) | max distance (m) |",
    "|---|---|---|",
  ]
  for name, (same, n, worst) in gaps.items():
    lines.append(f"| {name} | {same}/{n} | {worst:.3g} |")
  lines += [
    "",
    "| comparison | seed runs | cache ms/token NAVSIM / ours | ms/trajectory NAVSIM / ours |",
    "|---|---|---|---|",
  ]
  for name, rows in timings.items():
    if rows:
      nav_c, nav_s, our_c, our_s = (_mean([r[i] for r in rows]) for i in range(4))
      lines.append(
        f"| {name} | {len(rows)} | {1e3 * nav_c:.0f} / {1e3 * our_c:.1f} "
        f"({nav_c / our_c:.0f}x) | {1e3 * nav_s:.0f} / {1e3 * our_s:.2f} ({nav_s / our_s:.0f}x) |"
      )
  return "\n".join(lines)


def _mean(values) -> float:
  finite = [v for v in values if math.isfinite(v)]
  return sum(finite) / len(finite) if finite else math.nan


def _keep_fixture(
  dest: Path, world: Path, sets: Path, work: Path, seed: int, name: str, split: str
):
  """Copies a world, its sets and the official CSVs for the CI fixture test.

  Of the world it keeps what the compared splits read: their split files, the logs they name,
  the stage-2 scene pickles, the scenario labels and the maps of the locations those logs are
  in; no sensor blobs, no train logs.
  """
  import pickle

  import yaml

  target = dest / f"world_{seed}"
  src_root, dst_root = world / "openscene", target / "openscene"
  for folder in ("splits", "splits/scene_filter"):
    (dst_root / folder).mkdir(parents=True, exist_ok=True)
  for f in (f"splits/{split}.yaml", f"splits/scene_filter/{split}.yaml", "scenario_labels.json"):
    if (src_root / f).exists():
      shutil.copy(src_root / f, dst_root / f)
  split_file = yaml.safe_load((src_root / "splits" / f"{split}.yaml").read_text())
  data_split = split_file["data_split"]
  scene_filter = yaml.safe_load(
    (src_root / "splits" / "scene_filter" / f"{split}.yaml").read_text()
  )
  locations = set()
  for log in scene_filter["log_names"]:
    path = Path("navsim_logs") / data_split / f"{log}.pkl"
    (dst_root / path).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src_root / path, dst_root / path)
    locations.add(pickle.loads((src_root / path).read_bytes())[0]["map_location"])
  two_stage = src_root / (split_file.get("two_stage_folder") or split)
  if two_stage.is_dir():
    for f in ("synthetic_scenes_attributes.csv",):
      (dst_root / two_stage.name).mkdir(parents=True, exist_ok=True)
      shutil.copy(two_stage / f, dst_root / two_stage.name / f)
    shutil.copytree(
      two_stage / "synthetic_scene_pickles",
      dst_root / two_stage.name / "synthetic_scene_pickles",
      dirs_exist_ok=True,
    )
  (target / "maps").mkdir(parents=True, exist_ok=True)
  shutil.copy(world / "maps" / "nuplan-maps-v1.0.json", target / "maps" / "nuplan-maps-v1.0.json")
  for location in sorted(locations):
    if not (target / "maps" / location).exists():
      shutil.copytree(world / "maps" / location, target / "maps" / location)
  if not (target / sets.name).exists():
    shutil.copytree(sets, target / sets.name)
  official_dir = target / f"official_{name}"
  official_dir.mkdir(parents=True, exist_ok=True)
  for f in work.glob(f"official_{name}_*"):
    shutil.copy(f, official_dir / f.name)
  shutil.copy(work / f"pdm_closed_{name}.npz", official_dir / f"pdm_closed_{name}.npz")
  (official_dir / "config.json").write_text(
    json.dumps(
      dict(
        zip(
          ("name", "version", "split", "human_filter", "traffic"),
          next(c for c in CONFIGS if c[0] == name),
          strict=True,
        )
      )
      | {"sets": sets.name}
    )
  )


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  sub = p.add_subparsers(dest="command", required=True)
  r = sub.add_parser("run", help="generate worlds, run both halves, compare (our environment)")
  r.add_argument("--navsim-python", required=True, help="python of the NAVSIM environment")
  r.add_argument("--navsim-v2", required=True, help="NAVSIM checkout (main / v2.x)")
  r.add_argument("--navsim-v1", required=True, help="NAVSIM checkout of branch v1.1")
  r.add_argument("--navsim-pythonpath", default="", help="extra PYTHONPATH for NAVSIM's side")
  r.add_argument("--out", required=True)
  r.add_argument("--seeds", default="0")
  r.add_argument("--logs", type=int, default=8, help="train + test logs per world")
  r.add_argument("--test-logs", type=int, default=None, help="test logs of --logs (a quarter)")
  r.add_argument("--hard-logs", type=int, default=None, help="two-stage logs (logs // 4)")
  r.add_argument("--frames-per-log", type=int, default=40)
  r.add_argument("--two-stage-groups", type=int, default=3, help="stage-1 scenes per hard log")
  r.add_argument("--two-stage-pairs", type=int, default=3, help="stage-2 pairs per stage-1 scene")
  r.add_argument(
    "--scenarios",
    default="",
    help="scenario families of the worlds (the generator's --scenarios, e.g. "
    "human_violations,all); default: the plain world",
  )
  r.add_argument("--sets", default="", help="comma-separated subset of " + ",".join(SETS))
  r.add_argument(
    "--configs", default="", help="comma-separated subset of " + ",".join(c[0] for c in CONFIGS)
  )
  r.add_argument("--keep-fixtures", default="", help="copy worlds, sets and official CSVs here")
  r.add_argument("--reuse-ours", action="store_true", help="reuse our scores of an earlier run")
  o = sub.add_parser("official", help="NAVSIM's half (run in NAVSIM's environment)")
  o.add_argument("--split", required=True)
  o.add_argument("--version", choices=("v1", "v2"), required=True)
  o.add_argument("--human-filter", choices=("on", "off"), default="on")
  o.add_argument("--traffic", choices=("log_replay", "reactive"), default="log_replay")
  o.add_argument("--sets", required=True)
  o.add_argument("--out", required=True)
  o.add_argument("--name", required=True)
  a = p.parse_args(argv)
  if a.command == "official":
    try:
      import navsim  # noqa: F401
    except ImportError:
      print(
        "error: NAVSIM is not importable: run `official` with the Python of an environment that "
        "has NAVSIM's requirements and nuplan-devkit installed, with PYTHONPATH=<navsim checkout>",
        file=sys.stderr,
      )
      return 2
    return official(a)
  return run(a)


if __name__ == "__main__":
  sys.exit(main())
