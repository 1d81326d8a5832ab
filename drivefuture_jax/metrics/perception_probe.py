"""A linear probe of what a perception representation knows about the agents around the ego.

Ground truth of one log frame (`frame_state`, from its boxes, traffic lights and the map, in that
frame's own ego frame; x ahead, y left):

  lead_present, lead_gap          the nearest vehicle ahead in the ego lane; the gap is the arc
                                  length along the lane from the rear axle to its rear (centre
                                  minus half its length)
  adjacent_present, adjacent_x,   the nearest vehicle (by distance) in a lane next to the ego's
  adjacent_abs_y
  pedestrian_present,             the nearest pedestrian
  pedestrian_x, pedestrian_abs_y
  light_present, light_red        the first traffic-light-controlled lane connector on the ego
                                  lane ahead, and whether its light is red

The ego lane is the frame's route centerline (PDM-Closed's, `route.route_info` at the frame's
pose and route), so it bends with the road: a vehicle is in it where its centre lies within
`ProbeRegion.lane_half_width` of the centerline, in the next lane where between one and three
half widths. A connector is on the ego lane where its baseline path lies on the centerline.
Only agents inside the region count (x in [x_min, x_max], |y| <= half_width: what both the
camera BEV and the default raster cover); an absent agent leaves its continuous targets NaN,
which drops the token from those targets' regressions.

The probe (`probe_targets`): ridge regression from the centred features (the flattened BEV
tokens, one scale for all) to each target, cross-validated by group (folds = logs: each log's
tokens are predicted by a model fitted on the other logs, whose ridge strength an inner
cross-validation over those logs chose), scored by the R^2 of the out-of-fold predictions,
1 - SSE / SST around the target's mean, with the 95 % percentile interval of a token bootstrap
of those predictions.

Shapes: N tokens, P features, C centerline vertices, M boxes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from drivefuture_jax import geometry
from drivefuture_jax.data.errors import MapError, RouteError
from drivefuture_jax.data.maps import NuplanMap
from drivefuture_jax.data.scenes import Scene
from drivefuture_jax.metrics.intervals import Interval
from drivefuture_jax.metrics.pdm import route
from drivefuture_jax.metrics.pdm.geometry import polyline_project
from drivefuture_jax.metrics.pdm.scene_inputs import drivable_polygons
from drivefuture_jax.metrics.pdm.simulation import PACIFICA

TARGETS = (
  "lead_present",
  "lead_gap",
  "adjacent_present",
  "adjacent_x",
  "adjacent_abs_y",
  "pedestrian_present",
  "pedestrian_x",
  "pedestrian_abs_y",
  "light_present",
  "light_red",
)
VEHICLE_NAMES = ("vehicle",)
PEDESTRIAN_NAMES = ("pedestrian",)
ON_LANE_M = 0.5
"""A connector whose baseline path stays this close to the centerline is on the ego lane."""

LAMBDAS = tuple(float(v) for v in 10.0 ** np.arange(-3.0, 4.0))
"""Ridge strengths tried, on the kernel Z Z^T of centred features scaled to mean diagonal 1."""

MIN_TOKENS = 8
"""Tokens a target needs (with a value) for its R^2."""


class ProbeError(ValueError):
  """The probe's inputs do not allow a cross-validated fit."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProbeRegion:
  """Where agents count, in metres of the frame's ego frame.

  Attributes:
    x_min, x_max: the longitudinal range (the default: the raster's 8 m behind, the BEV's 32 m
      ahead).
    half_width: |y| at most this.
    lane_half_width: half a lane: the ego lane's half width, and the unit of the next lane's.
  """

  x_min: float = -8.0
  x_max: float = 32.0
  half_width: float = 16.0
  lane_half_width: float = 1.75

  def __post_init__(self):
    if not (self.x_min < self.x_max and self.half_width > 0 and self.lane_half_width > 0):
      raise ValueError(
        f"ProbeRegion needs x_min < x_max and positive widths, got {dataclasses.asdict(self)}"
      )

  def contains(self, xy: np.ndarray) -> np.ndarray:
    """(M, 2) ego-frame points -> (M,) bool."""
    return (
      (xy[:, 0] >= self.x_min) & (xy[:, 0] <= self.x_max) & (np.abs(xy[:, 1]) <= self.half_width)
    )


# ---------------------------------------------------------------------------------------------
# Ground truth


def agent_state(
  boxes: np.ndarray,
  names: Sequence[str],
  centerline: np.ndarray | None,
  region: ProbeRegion = ProbeRegion(),
) -> dict[str, float]:
  """The lead, adjacent-lane and pedestrian targets of one frame.

  Args:
    boxes: (M, 7) boxes in the frame's ego frame [x, y, z, length, width, height, yaw].
    names: (M,) class names.
    centerline: (C, 2) the ego lane's centre line in the ego frame; None where the frame has
      no route (the lane targets are then NaN, the pedestrian ones still computed).
    region: where agents count.

  Returns:
    The `TARGETS` other than the light's: presence flags 1.0 / 0.0, the rest NaN when absent.
  """
  boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
  names = np.asarray(names, dtype=str).reshape(-1)
  inside = region.contains(boxes[:, :2])
  out = dict.fromkeys(TARGETS[:8], np.nan)
  peds = boxes[inside & np.isin(names, PEDESTRIAN_NAMES)]
  out["pedestrian_present"] = float(len(peds) > 0)
  if len(peds):
    p = peds[np.argmin(np.hypot(peds[:, 0], peds[:, 1]))]
    out["pedestrian_x"], out["pedestrian_abs_y"] = float(p[0]), float(abs(p[1]))
  if centerline is None or len(centerline) < 2:
    return out
  cars = boxes[inside & np.isin(names, VEHICLE_NAMES)]
  along, lateral = polyline_project(centerline, cars[:, :2]) if len(cars) else (np.zeros(0),) * 2
  ego_along, _ = polyline_project(centerline, np.zeros((1, 2)))
  ahead = along - ego_along[0]
  half = region.lane_half_width
  lead = (lateral <= half) & (ahead > 0)
  out["lead_present"] = float(lead.any())
  if lead.any():
    gaps = ahead[lead] - cars[lead, 3] / 2.0
    out["lead_gap"] = float(gaps.min())
  beside = (lateral > half) & (lateral <= 3.0 * half)
  out["adjacent_present"] = float(beside.any())
  if beside.any():
    c = cars[beside][np.argmin(np.hypot(cars[beside, 0], cars[beside, 1]))]
    out["adjacent_x"], out["adjacent_abs_y"] = float(c[0]), float(abs(c[1]))
  return out


def light_state(
  connector_paths: Mapping[str, np.ndarray],
  red_ids: Sequence[str],
  centerline: np.ndarray | None,
  region: ProbeRegion = ProbeRegion(),
) -> dict[str, float]:
  """light_present and light_red of one frame.

  Args:
    connector_paths: controlled lane connector id -> (M, 2) baseline path in the ego frame.
    red_ids: the connectors whose light is red.
    centerline: (C, 2) the ego lane in the ego frame, or None (both targets are then NaN).
    region: `x_max` is how far ahead a light counts.

  Returns:
    light_present 1.0 / 0.0; light_red 1.0 / 0.0 for the first controlled connector on the ego
    lane that has not ended behind the rear axle and starts within `x_max` of it, NaN without one.
  """
  if centerline is None or len(centerline) < 2:
    return {"light_present": np.nan, "light_red": np.nan}
  ego_along = polyline_project(centerline, np.zeros((1, 2)))[0][0]
  first, red = np.inf, np.nan
  for cid, path in connector_paths.items():
    path = np.asarray(path, np.float64)[:, :2]
    along, lateral = polyline_project(centerline, path)
    if lateral.max() > ON_LANE_M:
      continue
    start, end = along.min() - ego_along, along.max() - ego_along
    if end > 0 and start <= region.x_max and start < first:
      first, red = start, float(cid in set(map(str, red_ids)))
  return {"light_present": float(np.isfinite(first)), "light_red": red}


def frame_centerline(scene: Scene, frame_index: int, nuplan_map: NuplanMap) -> np.ndarray | None:
  """(C, 2) the route centerline of a frame in its ego frame (PDM-Closed's, from the frame's pose
  and roadblock ids), or None where the frame has no route or it does not fit the map."""
  frame = scene.frames[frame_index]
  if not frame.roadblock_ids:
    return None
  pose = np.asarray(frame.ego_pose, np.float64)
  graph = route.road_graph(nuplan_map)
  center = geometry.along_heading(pose, PACIFICA.rear_axle_to_center)
  nearby = [
    p.id for p in drivable_polygons(graph, center, ()) if p.kind in ("lane", "lane_connector")
  ]
  try:
    info = route.route_info(graph, pose, frame.roadblock_ids, nearby)
  except (RouteError, MapError):
    return None
  return geometry.global_to_local_points(np.asarray(info.centerline)[:, :2], pose)


def frame_state(
  scene: Scene, frame_index: int, nuplan_map: NuplanMap, region: ProbeRegion = ProbeRegion()
) -> dict[str, float]:
  """All `TARGETS` of frame `frame_index` of a scene, in that frame's ego frame.

  Args:
    scene: the scene (no sensors needed).
    frame_index: index into `scene.frames` (the current frame, or the future one the future
      teacher encodes).
    nuplan_map: the scene's map.
    region: where agents count.

  Raises:
    ValueError: the frame's annotations are hidden (private test data has none).
  """
  frame = scene.frames[frame_index]
  if frame.annotations is None:
    raise ValueError(
      f"scene {scene.token} frame {frame_index} has no annotations: the probe needs a split "
      "with ground-truth boxes (not a private test split)"
    )
  pose = np.asarray(frame.ego_pose, np.float64)
  centerline = frame_centerline(scene, frame_index, nuplan_map)
  ann = frame.annotations
  out = agent_state(ann.boxes, ann.names, centerline, region)
  paths = {}
  for cid in frame.traffic_lights.lane_connector_ids.tolist():
    try:
      paths[str(cid)] = geometry.global_to_local_points(nuplan_map.baseline_path(cid), pose)
    except MapError:
      continue  # a light of a connector the map lacks (NAVSIM leaves those out too)
  out.update(light_state(paths, frame.traffic_lights.red_ids(), centerline, region))
  return out


# ---------------------------------------------------------------------------------------------
# Ridge regression, cross-validated by group


def _centre(train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
  """Subtracts the training rows' mean and divides everything by one scale, the training rows'
  RMS norm (so K = Z Z^T has mean diagonal 1 and the ridge strengths are relative). One scale
  for all columns: scaling each by its own std would blow up the features that barely vary in
  the training logs (BEV tokens have many) into the test logs' noise."""
  mean = train.mean(0)
  scale = float(np.sqrt(np.mean(np.sum((train - mean) ** 2, axis=1))))
  scale = scale if scale > 1e-12 else 1.0
  return [(x - mean) / scale for x in (train, *others)]


def ridge_predictions(
  x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, lambdas: Sequence[float] = LAMBDAS
) -> np.ndarray:
  """Ridge predictions of `x_test` for every ridge strength, fitted on the training rows.

  Kernel form (N_train x N_train, cheap for P >> N): with Z the centred, scaled features
  (`_centre`) and K = Z Z^T, the coefficients are alpha = (K + lambda I)^-1 (y - mean y); the
  intercept, the training mean, is not penalised.

  Args:
    x_train: (N, P); y_train: (N,); x_test: (Q, P).
    lambdas: ridge strengths (L,).

  Returns:
    (L, Q) predictions.
  """
  z_train, z_test = _centre(np.asarray(x_train, np.float64), np.asarray(x_test, np.float64))
  k = z_train @ z_train.T
  k_test = z_test @ z_train.T
  w, u = np.linalg.eigh(k)
  w = np.clip(w, 0.0, None)
  mean = float(np.mean(y_train))
  uy = u.T @ (np.asarray(y_train, np.float64) - mean)
  lam = np.asarray(lambdas, np.float64)[:, None]
  alpha = (uy[None] / (w[None] + lam)) @ u.T  # (L, N)
  return alpha @ k_test.T + mean


def _loo_errors(x: np.ndarray, y: np.ndarray, lambdas: Sequence[float]) -> np.ndarray:
  """(L,) leave-one-out squared errors of kernel ridge, in closed form (one training group)."""
  (z,) = _centre(np.asarray(x, np.float64))
  k = z @ z.T
  w, u = np.linalg.eigh(k)
  w = np.clip(w, 0.0, None)
  yc = y - y.mean()
  out = []
  for lam in lambdas:
    shrink = w / (w + lam)
    hat_diag = np.einsum("ij,j,ij->i", u, shrink, u)
    resid = yc - u @ (shrink * (u.T @ yc))
    out.append(float(np.sum((resid / np.maximum(1.0 - hat_diag, 1e-9)) ** 2)))
  return np.asarray(out)


def choose_lambda(
  x: np.ndarray, y: np.ndarray, groups: np.ndarray, lambdas: Sequence[float] = LAMBDAS
) -> float:
  """The ridge strength of least cross-validated squared error: leave one group out where the
  rows hold two groups or more, leave one row out within a single group."""
  ids = np.unique(groups)
  if len(ids) < 2:
    return float(lambdas[int(np.argmin(_loo_errors(x, y, lambdas)))])
  sse = np.zeros(len(lambdas))
  for g in ids:
    held = groups == g
    pred = ridge_predictions(x[~held], y[~held], x[held], lambdas)
    sse += np.sum((pred - y[held]) ** 2, axis=1)
  return float(lambdas[int(np.argmin(sse))])


def out_of_fold_predictions(
  features: np.ndarray, target: np.ndarray, groups: Sequence, lambdas: Sequence[float] = LAMBDAS
) -> np.ndarray:
  """Each group's rows predicted by ridge fitted on the other groups (strength by `choose_lambda`
  over those).

  Args:
    features: (N, P); target: (N,) finite; groups: (N,) group labels (logs), at least two.

  Returns:
    (N,) predictions.
  """
  x = np.asarray(features, np.float64).reshape(len(target), -1)
  y = np.asarray(target, np.float64)
  groups = np.asarray(groups)
  if len(np.unique(groups)) < 2:
    raise ProbeError(
      f"cross-validation by log needs tokens of at least 2 logs, got {len(np.unique(groups))}: "
      "probe a split with more logs (e.g. synthetic_train) or more tokens (--max-tokens 0)"
    )
  pred = np.empty_like(y)
  for g in np.unique(groups):
    held = groups == g
    xt, yt, gt = x[~held], y[~held], groups[~held]
    if len(yt) < 3:
      pred[held] = yt.mean()
      continue
    lam = choose_lambda(xt, yt, gt, lambdas)
    pred[held] = ridge_predictions(xt, yt, x[held], (lam,))[0]
  return pred


def r2_score(target: np.ndarray, prediction: np.ndarray) -> float:
  """1 - SSE / SST around the target's mean; NaN for a constant target."""
  y = np.asarray(target, np.float64)
  sst = float(np.sum((y - y.mean()) ** 2))
  if sst <= 1e-12 * max(len(y), 1):
    return float("nan")
  return 1.0 - float(np.sum((y - np.asarray(prediction, np.float64)) ** 2)) / sst


def bootstrap_r2(
  target: np.ndarray,
  prediction: np.ndarray,
  *,
  num_samples: int = 1000,
  confidence: float = 0.95,
  seed: int = 0,
) -> Interval:
  """R^2 of the predictions with the percentile interval of a token bootstrap (draws with a
  constant target are left out)."""
  y = np.asarray(target, np.float64)
  p = np.asarray(prediction, np.float64)
  idx = np.random.default_rng(seed).integers(0, len(y), (num_samples, len(y)))
  yb, pb = y[idx], p[idx]
  sst = np.sum((yb - yb.mean(1, keepdims=True)) ** 2, axis=1)
  sse = np.sum((yb - pb) ** 2, axis=1)
  ok = sst > 1e-12 * len(y)
  samples = 1.0 - sse[ok] / sst[ok]
  alpha = 100.0 * (1.0 - confidence) / 2.0
  low, high = np.percentile(samples, [alpha, 100.0 - alpha]) if ok.any() else (np.nan, np.nan)
  return Interval(r2_score(y, p), float(low), float(high))


def probe_targets(
  features: np.ndarray,
  targets: Mapping[str, np.ndarray],
  groups: Sequence,
  *,
  num_samples: int = 1000,
  seed: int = 0,
  lambdas: Sequence[float] = LAMBDAS,
) -> dict[str, dict]:
  """The probe of every target: cross-validated R^2 with its 95 % interval.

  Args:
    features: (N, ...) per token, flattened to (N, P).
    targets: name -> (N,) values, NaN where the token has none.
    groups: (N,) the tokens' logs.
    num_samples: bootstrap draws.
    seed: the draws' seed.
    lambdas: ridge strengths to choose from.

  Returns:
    name -> {"r2", "low", "high", "tokens", "logs", "varying_logs"} (floats, or None with a
    "note" where the target has fewer than `MIN_TOKENS` values, values from one log only, or
    one value). `varying_logs` counts the logs within which the target varies: a target
    constant within most logs (a lead car in every frame of a log, or in none) leaves the
    other logs' fit little to learn from, whatever the features hold.
  """
  x = np.asarray(features, np.float64)
  x = x.reshape(len(x), -1)
  groups = np.asarray(groups)
  if len(groups) != len(x):
    raise ProbeError(f"{len(x)} feature rows but {len(groups)} group labels")
  out = {}
  for name, values in targets.items():
    y = np.asarray(values, np.float64)
    if y.shape != (len(x),):
      raise ProbeError(f"target {name}: shape {y.shape}, expected ({len(x)},)")
    has = np.isfinite(y)
    logs = int(len(np.unique(groups[has])))
    varying = int(sum(np.ptp(y[has & (groups == g)]) > 0 for g in np.unique(groups[has])))
    row = {
      "r2": None,
      "low": None,
      "high": None,
      "tokens": int(has.sum()),
      "logs": logs,
      "varying_logs": varying,
    }
    if has.sum() < MIN_TOKENS:
      row["note"] = f"{int(has.sum())} tokens with a value (< {MIN_TOKENS})"
    elif logs < 2:
      row["note"] = "values from one log only: no cross-validation by log"
    elif np.ptp(y[has]) <= 0:
      row["note"] = f"constant ({y[has][0]:g}): R^2 undefined"
    else:
      pred = out_of_fold_predictions(x[has], y[has], groups[has], lambdas)
      interval = bootstrap_r2(y[has], pred, num_samples=num_samples, seed=seed)
      row.update(r2=interval.mean, low=interval.low, high=interval.high)
    out[name] = row
  return out


def probe_lines(result: Mapping[str, Mapping[str, Mapping]]) -> list[str]:
  """`probe:` lines of {frame: probe_targets(...)}, one per frame and target."""
  lines = []
  for frame, rows in result.items():
    for name, row in rows.items():
      where = f"({row['tokens']} tokens, {row['logs']} logs, varies in {row['varying_logs']})"
      if row["r2"] is None:
        lines.append(f"probe: {frame:<7} {name:<18} R2 -      {where}: {row['note']}")
      else:
        lines.append(
          f"probe: {frame:<7} {name:<18} R2 {row['r2']:+.3f} "
          f"[{row['low']:+.3f}, {row['high']:+.3f}] {where}"
        )
  return lines
