"""Aggregation of per-token scores: means, and NAVSIM's two-stage (pseudo closed-loop) scheme.

Two-stage (`scene_aggregator.py`, `run_pdm_score.py`, NAVSIM >= v2.1.2): each group holds a
stage-1 pair (orig at t = 0, prev at t = -0.5 s) and stage-2 pairs (syn_now, syn_prev). The
stage-2 scenes of a group are weighted by a Gaussian kernel of the distance between the stage-1
trajectory's endpoint (the planner's last output pose, global) and the stage-2 scene's start
(rear axle of its initial ego state), w_i = exp(-d_i^2 / (2 sigma^2)), normalised (uniform when
the sum is 0 or NaN). Per column: G = (S1(orig) * sum_i w_i S2(now_i) + S1(prev) * sum_i w'_i
S2(prev_i)) / 2, and the combined value is the mean of G over groups.

Shapes: N stage-2 scenes of a group.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from drivefuture_jax.data.splits import TwoStageMapping

SIGMA_SQUARED = 0.1


def gaussian_weights(
  endpoint: np.ndarray, starts: np.ndarray, *, sigma_squared: float = SIGMA_SQUARED
) -> np.ndarray:
  """Normalised Gaussian weights of stage-2 scenes.

  Args:
    endpoint: (2,) global stage-1 endpoint.
    starts: (N, 2) global start points of the stage-2 scenes.
    sigma_squared: kernel variance (m^2).

  Returns:
    (N,) weights summing to 1.
  """
  starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2)
  d2 = np.sum((starts - np.asarray(endpoint, dtype=np.float64)[None]) ** 2, axis=-1)
  w = np.exp(-d2 / (2.0 * sigma_squared))
  total = w.sum()
  if len(w) == 0:
    return w
  if np.isnan(total) or np.isclose(total, 0.0):
    return np.full(len(w), 1.0 / len(w))
  return w / total


def column_means(rows: Iterable[Mapping[str, float]], columns: Sequence[str]) -> dict:
  """Mean of each column over rows, NaN values skipped (None where a column has no value)."""
  rows = list(rows)
  out = {}
  for c in columns:
    vals = np.array([float(r[c]) for r in rows if r.get(c) is not None], dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    out[c] = float(vals.mean()) if len(vals) else None
  return out


def two_stage_scores(
  rows: Mapping[str, Mapping[str, float]],
  mapping: TwoStageMapping,
  columns: Sequence[str],
  *,
  sigma_squared: float = SIGMA_SQUARED,
) -> dict:
  """NAVSIM's two-stage aggregation.

  Args:
    rows: token -> row with the `columns` and, for stage-1 tokens, `endpoint_x`, `endpoint_y`;
      for stage-2 tokens `start_point_x`, `start_point_y`. Only valid rows should be given.
    mapping: the split's groups.
    columns: metric columns to aggregate (e.g. the sub-scores and `score`).
    sigma_squared: Gaussian kernel variance.

  Returns:
    dict with `combined`, `stage_one`, `stage_two` (column -> mean; `score` of combined is the
    two-stage EPDMS), `group_values` (stage-1 original token -> column -> the group's G, whose
    mean over groups is `combined`: the units a confidence interval resamples), `groups`
    (groups used) and `skipped_groups` (token -> why a group was left out: a missing or invalid
    token).
  """
  combined, stage_one, stage_two = [], [], []
  group_values = {}
  skipped = {}
  for g in mapping.groups:
    needed = [g.original_token, g.previous_token] + [t for p in g.synthetic_pairs for t in p]
    missing = [t for t in needed if t not in rows]
    if missing or not g.synthetic_pairs:
      skipped[g.original_token] = (
        f"tokens without a valid score: {missing[:3]}" if missing else "no stage-2 scenes"
      )
      continue
    per = {}
    for side, s1_token, s2_tokens in (
      ("now", g.original_token, [p[0] for p in g.synthetic_pairs]),
      ("prev", g.previous_token, [p[1] for p in g.synthetic_pairs]),
    ):
      s1 = rows[s1_token]
      endpoint = np.array([float(s1["endpoint_x"]), float(s1["endpoint_y"])])
      starts = np.array(
        [[float(rows[t]["start_point_x"]), float(rows[t]["start_point_y"])] for t in s2_tokens]
      )
      w = gaussian_weights(endpoint, starts, sigma_squared=sigma_squared)
      per[side] = {}
      for c in columns:
        s2 = np.array([float(rows[t][c]) for t in s2_tokens])
        per[side][c] = (float(s1[c]), float(np.dot(w, s2)))
    combined.append(
      {c: 0.5 * sum(a * b for a, b in (per["now"][c], per["prev"][c])) for c in columns}
    )
    group_values[g.original_token] = combined[-1]
    stage_one.append({c: 0.5 * (per["now"][c][0] + per["prev"][c][0]) for c in columns})
    stage_two.append({c: 0.5 * (per["now"][c][1] + per["prev"][c][1]) for c in columns})
  return {
    "combined": column_means(combined, columns),
    "stage_one": column_means(stage_one, columns),
    "stage_two": column_means(stage_two, columns),
    "group_values": group_values,
    "groups": len(combined),
    "skipped_groups": skipped,
  }


def finite_or_none(value) -> float | None:
  """JSON-safe float: None for NaN/inf/None."""
  if value is None:
    return None
  value = float(value)
  return value if math.isfinite(value) else None
