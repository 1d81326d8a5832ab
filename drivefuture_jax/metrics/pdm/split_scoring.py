"""Scoring given trajectories on a split: PDMS (v1) or EPDMS (v2), one- or two-stage.

`score_predictions(split, predictions, metric=..., output_dir=...)` builds (or reuses) the split's
metric caches, scores every token with a prediction and appends one row per token to
`output_dir/scores.csv` as soon as it is computed, so an interrupted run resumes where it
stopped; `output_dir/summary.json` holds the means and counts (and, for two-stage splits, the
two-stage aggregation of `aggregate.two_stage_scores`).

Two-frame extended comfort (EC, v2) pairs each token with the frame 0.5 s earlier: one-stage
with the previous token of the same log (|dt| <= 0.55 s) when it has a prediction (else EC is
NaN and weightless, as NAVSIM's one-stage script); two-stage with the partner of the mapping
(orig with prev, syn_now with syn_prev; both get the same EC).

`load_predictions(path)` reads the JSON `{token: [[x, y, heading] x 8]}` or a NAVSIM
submission pickle. Shapes: (8, 3) local rear-axle poses at 0.5 s per token.

Split tokens without a prediction are not scored (failed, left out of the means) and predictions
for tokens outside the split are ignored; both are printed on stderr when scoring starts, again
under the command line's summary (`coverage_warnings`), and counted in summary.json.
"""

from __future__ import annotations

import csv
import json
import os
import pickle
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from drivefuture_jax import geometry
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.metrics import submission
from drivefuture_jax.metrics.pdm import aggregate, scorer, split_caches, submetrics
from drivefuture_jax.metrics.pdm.metric_cache import SCENE_ORIGINAL, MetricCache
from drivefuture_jax.progress import progress_bar

METRICS = {"pdms": "v1", "epdms": "v2"}
COLUMNS = {
  "v1": (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "score",
  ),
  "v2": (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
    "score",
  ),
}
TWO_STAGE_COLUMNS = ("start_time", "endpoint_x", "endpoint_y", "start_point_x", "start_point_y")
EC_MAX_INTERVAL_S = 0.55


def csv_columns(version: str, two_stage: bool) -> list[str]:
  """Header of scores.csv: token, valid, the version's metrics, score (+ two-stage geometry)."""
  return ["token", "valid", *COLUMNS[version], *(TWO_STAGE_COLUMNS if two_stage else ())]


# ---------------------------------------------------------------------------------------------
# Predictions


_EXPECTED_POSES = "8 rows of 3 finite numbers [x, y, heading] (local rear-axle frame, 0.5 s steps)"
COVERAGE_EXAMPLES = 5
"""Example tokens named for missing and unused predictions (console and summary.json)."""


def _first_non_number(value, index: tuple[int, ...] = ()):
  """(index, value) of the first entry of nested lists / arrays that is not a real number, or
  None. Booleans are not numbers here."""
  if isinstance(value, bool | np.bool_):
    return index, value
  if isinstance(value, int | float | np.integer | np.floating):
    return None
  if isinstance(value, np.ndarray):
    if value.dtype.kind in "iuf":
      return None
    value = value.tolist()
  if isinstance(value, list | tuple):
    for i, item in enumerate(value):
      found = _first_non_number(item, (*index, i))
      if found is not None:
        return found
    return None
  return index, value


def _poses(token: str, value, where: str) -> np.ndarray:
  """Checks one prediction and returns it as float64 (8, 3).

  Raises:
    ValueError: naming `where` (the file), the token, the offending entry and what is expected.
  """
  value = getattr(value, "poses", value)
  bad = _first_non_number(value)
  if bad is not None:
    index, item = bad
    at = f" at {''.join(f'[{i}]' for i in index)}" if index else ""
    raise ValueError(
      f"{where}: token {token} has {item!r} ({type(item).__name__}){at} where a pose number "
      f"belongs; expected {_EXPECTED_POSES}"
    )
  try:
    arr = np.asarray(value, dtype=np.float64)
  except ValueError:  # ragged nesting: rows of different lengths
    lengths = [len(r) if isinstance(r, list | tuple) else 1 for r in value]
    raise ValueError(
      f"{where}: token {token} has rows of lengths {lengths}; expected {_EXPECTED_POSES}"
    ) from None
  if arr.shape != (8, 3) or not np.all(np.isfinite(arr)):
    raise ValueError(
      f"{where}: token {token} has poses of shape {arr.shape} (or non-finite values); expected "
      f"{_EXPECTED_POSES}"
    )
  return arr


def load_predictions(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """Reads predictions: JSON `{token: [[x, y, heading] x 8]}` or a NAVSIM submission pickle.

  A v1 submission with several seeds (a list of dicts) uses the first; a v2 submission merges
  first- and second-stage predictions (their tokens differ).

  Raises:
    ValueError: naming the file and the fix when the file is not one of these formats.
  """
  path = Path(path)
  if not path.is_file():
    raise ValueError(f"predictions file {path} does not exist")
  if path.suffix.lower() == ".json":
    try:
      raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
      raise ValueError(f"{path} is not readable JSON ({e})") from e
    if not isinstance(raw, dict):
      raise ValueError(f"{path}: expected a JSON object {{token: [[x, y, heading] x 8]}}")
    return {str(t): _poses(str(t), v, str(path)) for t, v in raw.items()}
  try:
    sub = submission.read_submission_poses(path)
  except (OSError, pickle.UnpicklingError, EOFError, AttributeError, TypeError) as e:
    raise ValueError(
      f"{path} is neither JSON nor a readable NAVSIM submission pickle ({type(e).__name__}: {e})"
    ) from e
  if not sub:
    raise ValueError(
      f"{path}: the pickle has no 'predictions' or 'first_stage_predictions' entries; write it "
      "with drivefuture_jax.metrics.submission.write_submission"
    )
  out = {}
  for key in ("predictions", "first_stage_predictions", "second_stage_predictions"):
    if sub.get(key):
      out.update({t: _poses(t, v, f"{path}[{key}]") for t, v in sub[key][0].items()})
  return out


def prediction_coverage(
  tokens: Iterable[str], predictions: Iterable[str], examples: int = COVERAGE_EXAMPLES
) -> dict:
  """How the predictions cover a split.

  Args:
    tokens: the split's tokens, in order.
    predictions: the tokens that have a prediction (a mapping's keys).
    examples: how many example tokens to keep of each kind.

  Returns:
    {"missing_predictions": split tokens without a prediction, "missing_prediction_examples":
    the first few of them, "unused_predictions": predictions for tokens not in the split,
    "unused_prediction_examples": the first few of those}.
  """
  tokens = list(tokens)
  predicted = set(predictions)
  in_split = set(tokens)
  missing = [t for t in tokens if t not in predicted]
  unused = [t for t in predictions if t not in in_split]
  return {
    "missing_predictions": len(missing),
    "missing_prediction_examples": missing[:examples],
    "unused_predictions": len(unused),
    "unused_prediction_examples": unused[:examples],
  }


def coverage_warnings(summary: Mapping, source: str | os.PathLike | None = None) -> list[str]:
  """Console lines for split tokens without predictions and predictions outside the split.

  Args:
    summary: holds "split", "tokens" and the `prediction_coverage` keys (summary.json does).
    source: the predictions file, named in the lines when given.

  Returns:
    One "warning: ..." line per problem; empty when the predictions match the split exactly.
  """
  src = f" in {source}" if source is not None else ""
  split, total = summary.get("split"), summary.get("tokens", 0)
  missing, unused = summary.get("missing_predictions", 0), summary.get("unused_predictions", 0)
  lines = []
  if missing:
    examples = ", ".join(summary.get("missing_prediction_examples", []))
    rest = total - missing
    lines.append(
      f"warning: {missing} of {total} tokens of split {split} {'has' if missing == 1 else 'have'} "
      f"no prediction{src} (e.g. {examples}): not scored (invalid rows, listed in summary.json's "
      f"failed_tokens); the mean scores cover the other {rest} token{'s' * (rest != 1)} only"
    )
  if unused:
    examples = ", ".join(summary.get("unused_prediction_examples", []))
    lines.append(
      f"warning: {unused} prediction{'s' * (unused != 1)}{src} "
      f"{'is' if unused == 1 else 'are'} for tokens not in split {split} (e.g. {examples}): "
      "ignored"
    )
  if total and missing == total:
    lines.append(
      f"warning: no token of split {split} has a prediction{src}: are they for another split? "
      "(--split)"
    )
  return lines


# ---------------------------------------------------------------------------------------------
# Output files


class ScoreFile:
  """scores.csv opened for appending; rows already present are read back for resuming."""

  def __init__(self, path: Path, columns: list[str]):
    self.path = path
    self.columns = columns
    self.rows: dict[str, dict] = {}
    if path.is_file() and path.stat().st_size > 0:
      with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames != columns:
          raise ValueError(
            f"{path} has columns {reader.fieldnames}, expected {columns}: it was written for "
            "another metric or split; pass a new --output folder or delete the file"
          )
        for row in reader:
          if row.get("token") and None not in row.values():
            self.rows[row["token"]] = _parse_row(row)
      # Rewrite the rows that parsed, dropping a torn last line of an interrupted run.
      self._rewrite()
    self._f = open(path, "a", newline="")
    self._w = csv.DictWriter(self._f, fieldnames=columns, extrasaction="ignore")
    if not self.rows:
      self._w.writeheader()
      self._f.flush()

  def _rewrite(self):
    tmp = self.path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
      w = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
      w.writeheader()
      for row in self.rows.values():
        w.writerow(_format_row(row))
    os.replace(tmp, self.path)

  def add(self, row: dict) -> None:
    self.rows[row["token"]] = row
    self._w.writerow(_format_row(row))
    self._f.flush()

  def close(self) -> None:
    self._f.close()


def unit_scores(output_dir: str | os.PathLike, column: str = "score") -> dict[str, float]:
  """The values whose mean is an evaluation's reported `column`, by unit (token or group).

  The units a confidence interval resamples: the valid tokens of scores.csv (the split's mean
  is their mean), or for a two-stage split the groups of summary.json (NAVSIM's two-stage
  aggregate is the mean of the groups' G, `aggregate.two_stage_scores`), keyed by the stage-1
  original token. NaN where a unit has no value (a weightless EC).

  Args:
    output_dir: an evaluation folder (score_predictions' output_dir: summary.json, scores.csv).
    column: a score column.

  Returns:
    unit -> value.

  Raises:
    FileNotFoundError: naming the folder when it holds no finished evaluation.
  """
  output_dir = Path(output_dir)
  summary_path = output_dir / "summary.json"
  if not summary_path.is_file():
    raise FileNotFoundError(f"{summary_path} does not exist: evaluate into {output_dir} first")
  summary = json.loads(summary_path.read_text())
  if "two_stage" in summary:
    groups = summary["two_stage"].get("group_values")
    if groups is None:
      raise ValueError(
        f"{summary_path} has no two-stage group values (written by an older version): delete "
        f"{output_dir / 'summary.json'} and rerun the evaluation, which reuses its scores"
      )
    return {t: np.nan if g.get(column) is None else float(g[column]) for t, g in groups.items()}
  with open(output_dir / "scores.csv", newline="") as f:
    rows = [r for r in csv.DictReader(f) if r.get("valid") == "True"]
  return {r["token"]: float(r[column]) if r.get(column) else np.nan for r in rows}


def _format_row(row: dict) -> dict:
  out = {}
  for k, v in row.items():
    if isinstance(v, bool | np.bool_):
      out[k] = "True" if v else "False"
    elif isinstance(v, float | np.floating):
      out[k] = "" if not np.isfinite(v) else repr(float(v))
    else:
      out[k] = v
  return out


def _parse_row(row: dict) -> dict:
  out = {"token": row["token"], "valid": row["valid"] == "True"}
  for k, v in row.items():
    if k not in ("token", "valid"):
      out[k] = float(v) if v not in ("", None) else float("nan")
  return out


# ---------------------------------------------------------------------------------------------
# Scoring


def _row(token: str, result: dict, version: str, index: int = 0) -> dict:
  row = {"token": token, "valid": True}
  for c in COLUMNS[version]:
    row[c] = float(result[c][index])
  return row


def _failed_row(token: str, version: str) -> dict:
  return {"token": token, "valid": False, **{c: float("nan") for c in COLUMNS[version]}}


def _endpoint(cache: MetricCache, poses: np.ndarray) -> np.ndarray:
  """Global (x, y) of the last output pose (the stage-1 endpoint of the two-stage weights)."""
  return geometry.local_to_global_points(poses[-1, :2], cache.ego_state[:3])


def _one_stage_partners(caches: Mapping[str, MetricCache]) -> dict[str, str]:
  """token -> previous token of the same log within 0.55 s (original scenes only)."""
  by_log: dict[str, list[tuple[int, str]]] = {}
  for t, c in caches.items():
    if c.scene_type == SCENE_ORIGINAL:
      by_log.setdefault(c.log_name, []).append((c.timestamp_us, t))
  out = {}
  for items in by_log.values():
    items.sort()
    for (t0, a), (t1, b) in zip(items[:-1], items[1:], strict=True):
      if 0 < (t1 - t0) * 1e-6 <= EC_MAX_INTERVAL_S:
        out[b] = a
  return out


def score_predictions(
  split: str | os.PathLike | Split,
  predictions: Mapping[str, np.ndarray],
  *,
  metric: str = "epdms",
  output_dir: str | os.PathLike,
  paths: NavsimPaths | None = None,
  workers: int | None = None,
  human_filter: str = "post_fix",
  progress: bool = True,
  traffic: str | None = None,
  source: str | os.PathLike | None = None,
) -> dict:
  """Scores trajectories of a split's tokens and writes scores.csv and summary.json.

  Split tokens without a prediction and predictions for other tokens are printed on stderr
  (`coverage_warnings`) and counted in summary.json.

  Args:
    split: a split name, a split / NAVSIM scene_filter YAML path, or a resolved `Split`.
    predictions: token -> (8, 3) local rear-axle poses (x, y, heading) at 0.5 s.
    metric: "pdms" (NAVSIM v1) or "epdms" (NAVSIM v2).
    output_dir: folder for scores.csv and summary.json (an existing scores.csv is resumed).
    paths: data roots (default: environment: OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT,
      NAVSIM_EXP_ROOT).
    workers: processes for building metric caches; None: `split_caches.default_workers` of
      the caches to build.
    human_filter: v2 human filter, "post_fix", "pre_fix" or "off" (`ScorerConfig`).
    progress: show progress bars.
    traffic: "log_replay" or "reactive_idm"; None picks NAVSIM's: reactive IDM traffic for
      two-stage splits (`run_pdm_score.py`), log replay otherwise.
    source: where the predictions come from (a file), named in the warnings and summary.json.

  Returns:
    The summary written to summary.json (its "traffic" names the mode used).
  """
  if metric not in METRICS:
    raise ValueError(f"metric must be one of {sorted(METRICS)}, got {metric!r}")
  version = METRICS[metric]
  paths = NavsimPaths.from_env() if paths is None else paths
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  mapping = split.two_stage_mapping
  two_stage = mapping is not None
  loader = split.scene_loader(paths, sensors=False)
  tokens = loader.tokens
  coverage = prediction_coverage(tokens, predictions)
  for line in coverage_warnings({"split": split.name, "tokens": len(tokens), **coverage}, source):
    print(line, file=sys.stderr, flush=True)
  preds = {}
  for t in tokens:
    if t in predictions:
      try:
        preds[t] = np.asarray(predictions[t], dtype=np.float64)
      except (TypeError, ValueError) as e:
        raise ValueError(
          f"token {t}: prediction is not numeric ({e}); expected {_EXPECTED_POSES}"
        ) from e
  for t, p in preds.items():
    if p.shape != (8, 3):
      raise ValueError(f"token {t}: prediction has shape {p.shape}, expected (8, 3)")
  out_dir = Path(output_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  scores = ScoreFile(out_dir / "scores.csv", csv_columns(version, two_stage))
  if traffic is None:
    traffic = "reactive_idm" if two_stage else "log_replay"
  cfg = scorer.ScorerConfig(version=version, human_filter=human_filter, traffic=traffic)
  try:
    pending = [t for t in tokens if t not in scores.rows]
    need = [t for t in pending if t in preds]
    if two_stage:
      partner = {}
      for g in mapping.groups:
        partner[g.original_token] = g.previous_token
        partner[g.previous_token] = g.original_token
        for now, prev in g.synthetic_pairs:
          partner[now], partner[prev] = prev, now
      need = sorted({*need, *(partner[t] for t in need if t in partner and partner[t] in preds)})
    report = split_caches.build_metric_caches(
      loader, version=version, paths=paths, tokens=need, workers=workers, progress=progress
    )
    caches = {t: report.load(t) for t in report.files}
    if not two_stage:
      partner = _one_stage_partners(caches) if version == "v2" else {}
    states = {}

    def sim(t):
      if t not in states:
        states[t] = scorer.simulate_poses(caches[t], preds[t])[0]
      return states[t]

    for t in progress_bar(pending, desc=f"scoring {metric}", disable=not progress or not pending):
      if t not in caches:
        scores.add({**_failed_row(t, version), **_geometry_nan(two_stage)})
        continue
      cache = caches[t]
      prev, ec = None, None
      mate = partner.get(t)
      if version == "v2" and mate in caches and mate in preds:
        if two_stage and cache.timestamp_us < caches[mate].timestamp_us:
          # The earlier frame of a pair takes the EC of the later one (NAVSIM's aggregator).
          ec = submetrics.two_frame_extended_comfort(sim(mate)[None], sim(t)[None])
        else:
          prev = sim(mate)
      result = scorer.score(
        cache, preds[t], config=cfg, prev_states=prev, two_frame_extended_comfort=ec
      )
      row = _row(t, result, version)
      if two_stage:
        end = _endpoint(cache, preds[t])
        row.update(
          start_time=cache.timestamp_us * 1e-6,
          endpoint_x=float(end[0]),
          endpoint_y=float(end[1]),
          start_point_x=float(cache.ego_state[0]),
          start_point_y=float(cache.ego_state[1]),
        )
      scores.add(row)
  finally:
    scores.close()
  summary = _summary(scores.rows, tokens, coverage, version, metric, split, mapping)
  if source is not None:
    summary["predictions_file"] = str(source)
  summary["traffic"] = traffic
  summary["metric_cache"] = {
    "root": str(report.root),
    "built": report.built,
    "reused": report.reused,
    "rebuilt_stale": report.stale,
  }
  summary["failed_tokens"] = {
    t: report.failed.get(t, "no prediction") for t in summary.pop("_failed")
  }
  (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
  return summary


def _geometry_nan(two_stage: bool) -> dict:
  return {c: float("nan") for c in TWO_STAGE_COLUMNS} if two_stage else {}


def _summary(rows, tokens, coverage, version, metric, split, mapping) -> dict:
  valid = [rows[t] for t in tokens if t in rows and rows[t]["valid"]]
  failed = [t for t in tokens if t not in rows or not rows[t]["valid"]]
  columns = list(COLUMNS[version])
  means = {
    k: aggregate.finite_or_none(v) for k, v in aggregate.column_means(valid, columns).items()
  }
  out = {
    "split": split.name,
    "metric": metric,
    "version": version,
    "tokens": len(tokens),
    "valid": len(valid),
    "failed": len(failed),
    **coverage,
    "means": means,
    "_failed": failed,
  }
  if mapping is not None:
    by_token = {r["token"]: r for r in valid}
    agg = aggregate.two_stage_scores(by_token, mapping, columns)
    out["two_stage"] = {
      k: ({c: aggregate.finite_or_none(v) for c, v in agg[k].items()})
      for k in ("combined", "stage_one", "stage_two")
    }
    out["two_stage"]["group_values"] = {
      t: {c: aggregate.finite_or_none(v) for c, v in g.items()}
      for t, g in agg["group_values"].items()
    }
    out["two_stage"]["groups"] = agg["groups"]
    out["two_stage"]["skipped_groups"] = agg["skipped_groups"]
    out["score"] = out["two_stage"]["combined"]["score"]
  else:
    out["score"] = means["score"]
  return out
