"""PDMS (NAVSIM v1) and EPDMS (NAVSIM v2) scores of planner trajectories from a metric cache.

`score(cache, poses)` simulates P trajectories and scores them in one vectorized pass, together
with the cache's PDM-Closed reference (needed for the progress normalisation) and, for the v2
human filter, the logged human trajectory. `score_batch` does the same for several scenes with a
single simulation call.

Shapes: P proposals, 8 poses at 0.5 s in the local rear-axle frame, T = 41 simulated states.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import numpy as np

from drivefuture_jax import geometry
from drivefuture_jax.metrics.pdm import reactive, simulation, submetrics
from drivefuture_jax.metrics.pdm.metric_cache import SCENE_ORIGINAL, MetricCache

MULTIPLICATIVE_V2 = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "traffic_light_compliance",
)
MULTIPLICATIVE_V1 = ("no_at_fault_collisions", "drivable_area_compliance")
TRAFFIC_MODES = ("log_replay", "reactive_idm")
FILTERED_COLUMNS = (
  "no_at_fault_collisions",
  "drivable_area_compliance",
  "driving_direction_compliance",
  "traffic_light_compliance",
  "ego_progress",
  "time_to_collision_within_bound",
  "lane_keeping",
  "history_comfort",
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScorerConfig:
  """Scorer constants of `PDMScorerConfig` for one NAVSIM version.

  Attributes:
    version: "v2" (EPDMS) or "v1" (PDMS).
    human_filter: "post_fix" (NAVSIM >= v2.2), "pre_fix" (sub-scores filtered, score not
      recomputed, as before commit 359c7f7) or "off". Only v2 original scenes are filtered.
    traffic: "log_replay" (agents replayed from the log, NAVSIM's one-stage default) or
      "reactive_idm" (vehicles follow their lanes with IDM and react to each simulated ego, as
      NAVSIM's two-stage `NavsimIDMTrafficAgents`); the PDM-Closed reference and the human
      trajectory are scored against the traffic of each row, as NAVSIM does.
    reactive: IDM constants of the reactive traffic.
  """

  version: Literal["v1", "v2"] = "v2"
  progress_weight: float = 5.0
  ttc_weight: float = 5.0
  lane_keeping_weight: float = 2.0
  history_comfort_weight: float = 2.0
  two_frame_extended_comfort_weight: float = 2.0
  comfortable_weight: float = 2.0  # v1
  driving_direction_horizon: float = 1.0
  driving_direction_compliance_threshold: float = 2.0
  driving_direction_violation_threshold: float = 6.0
  stopped_speed_threshold: float = 5e-3
  future_collision_horizon_window: float = 1.0
  progress_distance_threshold: float = 5.0
  lane_keeping_deviation_limit: float = 0.5
  lane_keeping_horizon_window: float = 2.0
  human_filter: Literal["post_fix", "pre_fix", "off"] = "post_fix"
  traffic: Literal["log_replay", "reactive_idm"] = "log_replay"
  reactive: reactive.ReactiveConfig = reactive.ReactiveConfig()

  def __post_init__(self):
    if self.version not in ("v1", "v2"):
      raise ValueError(f"version must be 'v1' or 'v2', got {self.version!r}")
    if self.human_filter not in ("post_fix", "pre_fix", "off"):
      raise ValueError(f"human_filter must be post_fix, pre_fix or off, got {self.human_filter}")
    if self.traffic not in TRAFFIC_MODES:
      raise ValueError(f"traffic must be one of {TRAFFIC_MODES}, got {self.traffic!r}")


def _weights(config: ScorerConfig, with_ec: np.ndarray | None = None):
  if config.version == "v1":
    return {
      "ego_progress": config.progress_weight,
      "time_to_collision_within_bound": config.ttc_weight,
      "comfort": config.comfortable_weight,
    }
  return {
    "ego_progress": config.progress_weight,
    "time_to_collision_within_bound": config.ttc_weight,
    "lane_keeping": config.lane_keeping_weight,
    "history_comfort": config.history_comfort_weight,
  }


def _final_score(m: dict[str, np.ndarray], config: ScorerConfig) -> np.ndarray:
  """prod(multiplicative) * sum(w * m) / sum(w); v2 adds EC with weight 0 where it is NaN."""
  w = _weights(config)
  num = sum(wt * m[k] for k, wt in w.items())
  den = sum(w.values())
  if config.version == "v2":
    ec = m["two_frame_extended_comfort"]
    has = np.isfinite(ec)
    num = num + np.where(has, config.two_frame_extended_comfort_weight * np.nan_to_num(ec), 0.0)
    den = den + np.where(has, config.two_frame_extended_comfort_weight, 0.0)
  return m["multiplicative_metrics_prod"] * num / den


def _pdm_score_no_ec(m: dict[str, np.ndarray], config: ScorerConfig) -> np.ndarray:
  w = _weights(config)
  return m["multiplicative_metrics_prod"] * sum(wt * m[k] for k, wt in w.items()) / sum(w.values())


def _score_rows(
  states: np.ndarray,
  cache: MetricCache,
  config: ScorerConfig,
  history_rows: np.ndarray,
  traffic=None,
  areas_out: dict | None = None,
) -> dict[str, np.ndarray]:
  """Raw sub-metrics of simulated rows (P', T, 11); EP is normalised by the caller.

  Args:
    traffic: optional per-row agents (boxes, velocity, valid) from `reactive.simulate`.
    areas_out: optional dict that receives the rows' coords and map flags.
  """
  coords = submetrics.ego_coords(states)
  areas = submetrics.ego_areas(coords, states, cache)
  if areas_out is not None:
    areas_out.update(coords=coords, areas=areas)
  out = {}
  extra = {} if traffic is None else {"traffic": traffic}
  out["no_at_fault_collisions"], _ = submetrics.no_at_fault_collision(
    states, coords, areas, cache, **extra
  )
  out["drivable_area_compliance"] = submetrics.drivable_area_compliance(areas)
  out["driving_direction_compliance"] = submetrics.driving_direction_compliance(
    coords,
    areas,
    intersection_exception=config.version == "v2",
    horizon_steps=int(config.driving_direction_horizon / 0.1),
    compliance_threshold=config.driving_direction_compliance_threshold,
    violation_threshold=config.driving_direction_violation_threshold,
  )
  t = states.shape[1]
  along = None
  if config.version == "v2":
    out["traffic_light_compliance"] = submetrics.traffic_light_compliance(coords, cache)
    n_eval = (t - 1) - (int(config.future_collision_horizon_window * 10) - 1) + 1
    along, dist = submetrics.centerline_projection(coords, cache)
    out["lane_keeping"] = submetrics.lane_keeping(
      coords,
      areas,
      cache,
      deviation_limit=config.lane_keeping_deviation_limit,
      window_steps=int(np.ceil(config.lane_keeping_horizon_window / 0.1 - 1e-9)),
      dist=dist,
    )
    hc = np.ones(states.shape[0])
    past = cache.human_past_states
    if len(past) and history_rows.any():
      padded = np.concatenate(
        [np.broadcast_to(past, (int(history_rows.sum()),) + past.shape), states[history_rows]],
        axis=1,
      )
      hc[history_rows] = submetrics.is_comfortable(padded, center_acceleration=True)
    out["history_comfort"] = hc
  else:
    n_eval = t
    out["comfort"] = submetrics.is_comfortable(states, center_acceleration=False).astype(float)
  out["time_to_collision_within_bound"] = submetrics.time_to_collision(
    states,
    coords,
    areas,
    cache,
    num_eval_steps=n_eval,
    horizon_s=config.future_collision_horizon_window,
    stopped_speed=config.stopped_speed_threshold,
    **extra,
  )
  out["raw_progress"] = submetrics.raw_progress(coords, cache, along=along)
  names = MULTIPLICATIVE_V2 if config.version == "v2" else MULTIPLICATIVE_V1
  out["multiplicative_metrics_prod"] = np.prod([out[k] for k in names], axis=0)
  return out


def _normalise_progress(raw, prod, ref_masked, config):
  """EP of each row scored in a batch with the PDM-Closed reference (masked progress ref)."""
  masked = raw * prod
  norm = np.maximum(masked, ref_masked)
  big = norm > config.progress_distance_threshold
  safe = np.where(big, norm, 1.0)
  if config.version == "v2":
    return np.where(big, np.clip(raw / safe, 0.0, 1.0), 1.0)
  return np.where(big, masked / safe, np.where(prod == 0.0, 0.0, 1.0))


def _states_for(cache: MetricCache, poses: np.ndarray, human: bool) -> tuple[np.ndarray, int]:
  """Reference poses (rows, 41, 3) of [proposals, PDM-Closed, human?] in global coordinates."""
  origin = cache.ego_state[:3]
  glob = geometry.local_to_global(poses, origin)
  start = cache.timestamp_us
  rows = [
    simulation.interpolate_poses(glob, np.broadcast_to(origin, (len(poses), 3)), start_us=start)
  ]
  rows.append(simulation.resample_reference(cache.pdm_closed_poses, start)[None])
  if human:
    hg = geometry.local_to_global(cache.human_future[None], origin)
    rows.append(simulation.interpolate_poses(hg, origin[None], start_us=start))
  return np.concatenate(rows, axis=0), len(rows) - 1


def simulate_poses(cache: MetricCache, poses: np.ndarray) -> np.ndarray:
  """Simulated states of planner trajectories, as `score` simulates them (e.g. for EC partners).

  Args:
    cache: the scene's metric cache.
    poses: (P, 8, 3) local rear-axle poses at 0.5 s, or (8, 3).

  Returns:
    (P, 41, 11) global simulated states.
  """
  pz = np.asarray(poses, dtype=np.float64)
  pz = pz[None] if pz.ndim == 2 else pz
  origin = cache.ego_state[:3]
  glob = geometry.local_to_global(pz, origin)
  ref = simulation.interpolate_poses(
    glob, np.broadcast_to(origin, (len(pz), 3)), start_us=cache.timestamp_us
  )
  return simulation.simulate(ref, np.broadcast_to(cache.ego_state, (len(pz), 11)))


def _uses_human(cache: MetricCache, config: ScorerConfig) -> bool:
  return (
    config.version == "v2"
    and config.human_filter != "off"
    and cache.scene_type == SCENE_ORIGINAL
    and cache.has_human
  )


def _finish(cache, config, states, p, human, prev_states, ec=None):
  history = np.arange(len(states)) < p
  if config.traffic == "reactive_idm":
    traffic = reactive.simulate(cache, states, config.reactive)
    geo = {}
    m = _score_rows(states, cache, config, history_rows=history, traffic=traffic, areas_out=geo)
    prod, raw = m["multiplicative_metrics_prod"], m["raw_progress"]
    # NAVSIM scores the reference against the traffic of the row it is batched with.
    n = len(states)
    ref_states = np.broadcast_to(states[p], states.shape)
    ref_coords = np.broadcast_to(geo["coords"][p], geo["coords"].shape)
    ref_areas = {k: np.broadcast_to(v[p], v.shape) for k, v in geo["areas"].items()}
    ref_nc, _ = submetrics.no_at_fault_collision(
      ref_states, ref_coords, ref_areas, cache, traffic=traffic
    )
    names = MULTIPLICATIVE_V2 if config.version == "v2" else MULTIPLICATIVE_V1
    others = np.prod([m[k][p] for k in names if k != "no_at_fault_collisions"])
    ref_masked = raw[p] * others * ref_nc[:n]
  else:
    m = _score_rows(states, cache, config, history_rows=history)
    prod, raw = m["multiplicative_metrics_prod"], m["raw_progress"]
    ref_masked = raw[p] * prod[p]
  ep = _normalise_progress(raw, prod, ref_masked, config)
  m["ego_progress"] = ep
  rows = {k: v[:p] for k, v in m.items()}
  if config.version == "v2":
    if ec is not None:
      rows["two_frame_extended_comfort"] = np.broadcast_to(np.asarray(ec, np.float64), (p,)).copy()
    elif prev_states is not None:
      rows["two_frame_extended_comfort"] = submetrics.two_frame_extended_comfort(
        states[:p], np.broadcast_to(prev_states, states[:p].shape)
      )
    else:
      rows["two_frame_extended_comfort"] = np.full(p, np.nan)
  rows["pdm_score"] = _pdm_score_no_ec(rows, config)
  if human:
    hum = {k: v[p + 1] for k, v in m.items()}
    names = MULTIPLICATIVE_V2
    stale_prod = rows["multiplicative_metrics_prod"].copy()
    stale = {k: rows[k].copy() for k in FILTERED_COLUMNS}
    for k in FILTERED_COLUMNS:
      if hum[k] == 0.0:
        rows[k] = np.ones(p)
    rows["human_filter_applied"] = np.array([bool(any(hum[k] == 0.0 for k in FILTERED_COLUMNS))])
    if config.human_filter == "post_fix":
      rows["multiplicative_metrics_prod"] = np.prod([rows[k] for k in names], axis=0)
      rows["score"] = _final_score(rows, config)
    else:
      rows["score"] = _final_score(
        {**rows, **stale, "multiplicative_metrics_prod": stale_prod}, config
      )
  else:
    rows["score"] = _final_score(rows, config)
  rows["simulated_states"] = states[:p]
  rows["valid"] = np.ones(p, dtype=bool)
  return rows


def score(
  cache: MetricCache,
  poses: np.ndarray,
  *,
  config: ScorerConfig = ScorerConfig(),
  prev_states: np.ndarray | None = None,
  two_frame_extended_comfort: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
  """Scores P trajectories of one scene.

  Args:
    cache: the scene's metric cache (its version must match `config.version`).
    poses: (P, 8, 3) local rear-axle (x, y, heading) at 0.5 s, or (8, 3).
    config: scorer configuration.
    prev_states: optional (P, 41, 11) or (41, 11) simulated states of the same planner at the
      frame 0.5 s earlier; enables two-frame extended comfort (EC), else EC is NaN and weightless.
    two_frame_extended_comfort: optional (P,) EC values computed elsewhere (e.g. the earlier
      frame of a two-stage pair takes the EC of the later one); overrides `prev_states`.

  Returns:
    dict of (P,) arrays with NAVSIM's column names (no_at_fault_collisions,
    drivable_area_compliance, driving_direction_compliance, traffic_light_compliance,
    ego_progress, time_to_collision_within_bound, lane_keeping, history_comfort,
    two_frame_extended_comfort for v2; comfort for v1; multiplicative_metrics_prod, pdm_score,
    score), plus raw_progress and simulated_states (P, 41, 11).
  """
  return score_batch(
    [cache],
    [poses],
    config=config,
    prev_states=[prev_states],
    two_frame_extended_comfort=[two_frame_extended_comfort],
  )[0]


def score_batch(
  caches: Sequence[MetricCache],
  poses: Sequence[np.ndarray],
  *,
  config: ScorerConfig = ScorerConfig(),
  prev_states: Sequence[np.ndarray | None] | None = None,
  two_frame_extended_comfort: Sequence[np.ndarray | None] | None = None,
):
  """Scores the trajectories of several scenes; one simulation call covers all of them.

  Args:
    caches: S metric caches.
    poses: S arrays (P_s, 8, 3) (or (8, 3)).
    config: scorer configuration.
    prev_states: optional S entries for EC (see `score`).
    two_frame_extended_comfort: optional S entries of given EC values (see `score`).

  Returns:
    list of S dicts as returned by `score`.
  """
  if len(caches) != len(poses):
    raise ValueError(f"{len(caches)} caches but {len(poses)} pose arrays")
  prev_states = prev_states or [None] * len(caches)
  given_ec = two_frame_extended_comfort or [None] * len(caches)
  refs, inits, meta = [], [], []
  for cache, pz in zip(caches, poses, strict=True):
    if cache.version != config.version:
      raise ValueError(
        f"token {cache.token}: cache is {cache.version} but the scorer is {config.version}; "
        "build the cache for the scorer's version"
      )
    pz = np.asarray(pz, dtype=np.float64)
    if pz.ndim == 2:
      pz = pz[None]
    if pz.ndim != 3 or pz.shape[-1] != 3:
      raise ValueError(f"token {cache.token}: poses must be (P, N, 3), got {pz.shape}")
    human = _uses_human(cache, config)
    ref, _ = _states_for(cache, pz, human)
    refs.append(ref)
    inits.append(np.broadcast_to(cache.ego_state, (len(ref), 11)))
    meta.append((len(pz), human, len(ref)))
  states = simulation.simulate(np.concatenate(refs), np.concatenate(inits))
  out, start = [], 0
  for cache, (p, human, n), prev, ec in zip(caches, meta, prev_states, given_ec, strict=True):
    out.append(_finish(cache, config, states[start : start + n], p, human, prev, ec))
    start += n
  return out
