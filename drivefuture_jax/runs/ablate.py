"""The ablation harness: the paper's switches as named rows, trained and evaluated per seed.

  python -m drivefuture_jax.runs.ablate --config configs/demo.py --rows demo --seeds 3 \\
      --splits synthetic_test,synthetic_hard_two_stage --out runs/ablate [--config.a.b=value ...]

A row is a set of config overrides (`ROWS`); `--rows` takes names or presets (`PRESETS`: the
paper's Table 4 and Table 5, and `demo`). Rows whose training overrides are equal share one
training run per seed (`no_pfg` only changes the sampler: it samples from `full`'s checkpoints).
Everything lands under OUT:

  train/<training key>/seed<s>/     train.py's workdir (checkpoints, config.json, metrics.jsonl)
  eval/<row>/seed<s>/<split>/       evaluate.py's outputs (scores.csv, summary.json, ...)
  table.md, table.csv, epdms.png    the table and its plot

A killed sweep continues where it stopped: training resumes from its checkpoints, evaluation
from its sampled batches and score rows, and finished cells are skipped. The same command runs
on a GPU or across hosts (training uses every device; see README).

The table gives, per row and split, EPDMS and every sub-metric as the mean over seeds of the
token means, a 95 % bootstrap interval over seeds and tokens (`metrics.intervals`), and the
paired difference to the reference row (`full` when present). Two-stage splits report NAVSIM's
two-stage aggregate, the mean over the split's groups of each group's G (stage-1 score times the
weighted stage-2 scores), with the interval over seeds and groups. A world generated with
`--scenarios` (its `scenario_labels.json` in OPENSCENE_DATA_ROOT) adds, per token-mean split,
the score of each scenario family's tokens (`scenario_<family>` columns in table.csv, a "by
scenario family" table in table.md).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import pathlib
import sys
from collections.abc import Sequence

import ml_collections
import numpy as np
from matplotlib.figure import Figure

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.synthetic.scenarios import ScenarioLabels, read_labels
from drivefuture_jax.metrics.intervals import Interval, bootstrap_interval, paired_difference
from drivefuture_jax.metrics.pdm.split_scoring import COLUMNS, METRICS, unit_scores
from drivefuture_jax.runs.configs import apply_overrides, load_config, split_overrides
from drivefuture_jax.runs.evaluation import evaluate_planner
from drivefuture_jax.runs.training import train
from drivefuture_jax.training.compile_cache import enable_compilation_cache


@dataclasses.dataclass(frozen=True)
class Row:
  """One row of an ablation table.

  Attributes:
    train: overrides that change what is trained (`a.b=value`).
    sample: overrides of evaluation only (the sampler).
    about: what the row tests, in the paper's words.
  """

  train: tuple[str, ...] = ()
  sample: tuple[str, ...] = ()
  about: str = ""


ROWS = {
  "full": Row(about="DriveFuture as the paper trains and samples it"),
  "no_wm": Row(("model.use_wm=False",), about="no latent dynamics predictor: a plain DiT planner"),
  "no_future_frames": Row(
    ("model.use_interact=False",), about="Table 4 row 1: no future frame in training (FF off)"
  ),
  "mse": Row(
    ("train.future_supervision='mse'", "model.use_interact=False"),
    about="Table 4 row 2: MSE supervision of the future latent instead of the implicit one",
  ),
  "no_heuristic": Row(
    ("train.p_gt=0.0", "train.p_kin=0.0", "train.p_null=1.0"),
    ("sampler.use_kinematic_extrap=False",),
    about="Table 4 row 3: no kinematic guidance, no GT-guided training",
  ),
  "no_pfg": Row(sample=("sampler.use_dspcfg=False",), about="PFG off: one conditional branch"),
  "no_kin": Row(sample=("sampler.use_kinematic_extrap=False",), about="no kinematic branch"),
  "no_tweedie": Row(sample=("sampler.w_tw_max=0.0",), about="no Tweedie branch"),
  "alpha_one": Row(("train.force_alpha_one=True",), about="LatentAlign off: alpha = 1 throughout"),
  "q4": Row(("model.wm_queries=4",), about="Table 5: q_s = 4 future queries"),
  "q64": Row(("model.wm_queries=64",), about="Table 5: q_s = 64 future queries"),
  "tf2": Row(("model.future_frame_offset=2",), about="Table 5: t_f = 1.0 s"),
  "tf4": Row(("model.future_frame_offset=4",), about="Table 5: t_f = 2.0 s"),
  "e0_070": Row(("train.latent_align_e0=0.70",), about="Table 5: e_0 = 0.70 E"),
  "e0_095": Row(("train.latent_align_e0=0.95",), about="Table 5: e_0 = 0.95 E"),
}
"""The paper's switches as rows (Tables 4 and 5; `full` is the reference)."""

PRESETS = {
  "table4": ("no_future_frames", "mse", "no_heuristic", "full"),
  "table5": ("q4", "full", "q64", "tf2", "tf4", "e0_070", "e0_095"),
  "demo": ("full", "no_wm", "no_pfg"),
}
REFERENCE = "full"


def resolve_rows(spec: str) -> list[str]:
  """Row names from `--rows`: comma-separated names and presets, in order, without repeats."""
  names: list[str] = []
  for item in (s.strip() for s in spec.split(",") if s.strip()):
    expanded = PRESETS.get(item, (item,))
    for name in expanded:
      if name not in ROWS:
        raise ValueError(
          f"unknown ablation row {name!r}; rows: {', '.join(ROWS)}; presets: {', '.join(PRESETS)}"
        )
      if name not in names:
        names.append(name)
  if not names:
    raise ValueError("--rows names no row")
  return names


def training_key(row: Row) -> str:
  """The folder name of a row's training: equal training overrides, one training."""
  if not row.train:
    return "base"
  text = "\n".join(sorted(row.train))
  slug = "_".join(o.split("=")[0].split(".")[-1] for o in sorted(row.train))[:40]
  return f"{slug}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"


def _with(config: ml_collections.ConfigDict, overrides: Sequence[str], seed: int):
  config = config.copy_and_resolve_references()
  apply_overrides(config, overrides)
  config.seed = seed
  return config


@dataclasses.dataclass(frozen=True)
class Sweep:
  """What to run: the base config (with the command line's overrides), rows, seeds, splits."""

  config: ml_collections.ConfigDict
  rows: tuple[str, ...]
  seeds: tuple[int, ...]
  splits: tuple[str, ...]
  out: pathlib.Path
  metric: str = "epdms"
  workers: int = 1
  labels_root: pathlib.Path | None = None  # scenario labels' folder (default OPENSCENE_DATA_ROOT)

  def train_dir(self, row: str, seed: int) -> pathlib.Path:
    return self.out / "train" / training_key(ROWS[row]) / f"seed{seed}"

  def eval_dir(self, row: str, seed: int, split: str) -> pathlib.Path:
    return self.out / "eval" / row / f"seed{seed}" / pathlib.Path(split).stem


def run_sweep(sweep: Sweep, *, progress: bool = True) -> pathlib.Path:
  """Trains and evaluates every (seed, row, split) not done yet, then writes the table.

  Seeds run in the outer loop, so a partial sweep already has every row for the first seeds.

  Returns:
    The path of table.md.
  """
  enable_compilation_cache()
  for seed in sweep.seeds:
    for name in sweep.rows:
      row = ROWS[name]
      workdir = sweep.train_dir(name, seed)
      if not (workdir / "done.json").exists():
        if progress:
          print(f"[ablate] training {name} (seed {seed}) in {workdir}", flush=True)
        result = train(_with(sweep.config, row.train, seed), workdir, progress=progress)
        if result.stopped_by_signal:
          raise SystemExit(f"training of {name} seed {seed} stopped by a signal; rerun to resume")
        (workdir / "done.json").write_text(json.dumps({"step": result.step}) + "\n")
      for split in sweep.splits:
        out = sweep.eval_dir(name, seed, split)
        if (out / "summary.json").exists():
          continue
        if progress:
          print(f"[ablate] evaluating {name} (seed {seed}) on {split}", flush=True)
        evaluate_planner(
          _with(sweep.config, (*row.train, *row.sample), seed),
          split,
          out,
          workdir=workdir,
          metric=sweep.metric,
          num_plots=0,
          workers=sweep.workers,
          progress=progress,
        )
  return write_table(sweep)


# ---------------------------------------------------------------------------------------------
# The table


def _read_scores(path: pathlib.Path, columns: Sequence[str]) -> dict[str, dict[str, float]]:
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  return {
    r["token"]: {c: float(r[c]) if r.get(c) not in (None, "") else np.nan for c in columns}
    for r in rows
  }


def token_values(sweep: Sweep, row: str, split: str, column: str) -> tuple[list, np.ndarray]:
  """The tokens (sorted, as the first seed scored them) and their (S, N) values."""
  columns = COLUMNS[METRICS[sweep.metric]]
  per_seed = [
    _read_scores(sweep.eval_dir(row, s, split) / "scores.csv", columns) for s in sweep.seeds
  ]
  tokens = sorted(per_seed[0])
  values = [[scores.get(t, {}).get(column, np.nan) for t in tokens] for scores in per_seed]
  return tokens, np.array(values).reshape(len(per_seed), len(tokens))


def cell_values(sweep: Sweep, row: str, split: str, column: str) -> np.ndarray:
  """(S, N) per-token values of one row and split, tokens in the reference order."""
  return token_values(sweep, row, split, column)[1]


def scenario_labels(sweep: Sweep) -> ScenarioLabels | None:
  """The world's scenario labels, or None for a world generated without `--scenarios`."""
  root = sweep.labels_root or NavsimPaths.from_env().openscene_data_root
  return None if root is None else read_labels(root, required=False)


def family_scores(sweep: Sweep, row: str, split: str, labels: ScenarioLabels) -> dict:
  """Family -> (interval of the score over seeds and the family's tokens, token count)."""
  tokens, score = token_values(sweep, row, split, "score")
  out = {}
  for family in dict.fromkeys((*labels.families, *sorted(set(labels.tokens.values())))):
    mine = [i for i, t in enumerate(tokens) if labels.tokens.get(t) == family]
    if mine:
      out[family] = (bootstrap_interval(score[:, mine]), len(mine))
  return out


def _two_stage(sweep: Sweep, row: str, split: str) -> bool:
  """Whether the split was scored two-stage (its evaluation's summary.json says)."""
  summary = json.loads((sweep.eval_dir(row, sweep.seeds[0], split) / "summary.json").read_text())
  return "two_stage" in summary


def _group_scores(sweep: Sweep, row: str, split: str, column: str = "score") -> np.ndarray:
  """(S, G) the two-stage groups' G values of `column` per seed (their mean is NAVSIM's
  two-stage aggregate), groups in the first seed's order."""
  per_seed = [unit_scores(sweep.eval_dir(row, s, split), column) for s in sweep.seeds]
  groups = list(per_seed[0])
  return np.array([[u.get(g, np.nan) for g in groups] for u in per_seed]).reshape(
    len(per_seed), len(groups)
  )


def table_rows(sweep: Sweep) -> list[dict]:
  """One dict per (split, row): score and sub-metric intervals, paired difference to `full`."""
  columns = COLUMNS[METRICS[sweep.metric]]
  reference = REFERENCE if REFERENCE in sweep.rows else sweep.rows[0]
  labels = scenario_labels(sweep)
  out = []
  for split in sweep.splits:
    two_stage = _two_stage(sweep, reference, split)
    ref = _group_scores(sweep, reference, split) if two_stage else None
    if not two_stage:
      ref = cell_values(sweep, reference, split, "score")
    for name in sweep.rows:
      entry = {"split": pathlib.Path(split).stem, "row": name, "two_stage": two_stage}
      score = (
        _group_scores(sweep, name, split) if two_stage else cell_values(sweep, name, split, "score")
      )
      entry["score"] = bootstrap_interval(score)
      entry["diff"] = paired_difference(score, ref) if name != reference else None
      entry["tokens"] = score.shape[1]
      for c in columns:
        if c == "score":
          continue
        values = (
          _group_scores(sweep, name, split, c) if two_stage else cell_values(sweep, name, split, c)
        )
        if np.isfinite(values).any(axis=1).all():
          entry[c] = bootstrap_interval(values)
      entry["families"] = (
        family_scores(sweep, name, split, labels) if labels and not two_stage else {}
      )
      out.append(entry)
  return out


SHORT = {
  "no_at_fault_collisions": "NC",
  "drivable_area_compliance": "DAC",
  "driving_direction_compliance": "DDC",
  "traffic_light_compliance": "TLC",
  "ego_progress": "EP",
  "time_to_collision_within_bound": "TTC",
  "lane_keeping": "LK",
  "history_comfort": "HC",
  "two_frame_extended_comfort": "EC",
  "comfort": "C",
}


def write_table(sweep: Sweep) -> pathlib.Path:
  """table.md, table.csv and epdms.png under `sweep.out`."""
  rows = table_rows(sweep)
  metric_name = sweep.metric.upper()
  subs = [c for c in COLUMNS[METRICS[sweep.metric]] if c != "score"]
  reference = REFERENCE if REFERENCE in sweep.rows else sweep.rows[0]
  seeds = len(sweep.seeds)
  lines = [
    f"# Ablation: {', '.join(sweep.rows)} ({seeds} seed{'s' * (seeds > 1)})",
    "",
    f"{metric_name} and sub-metrics x 100: mean over seeds of the token means, [95 % bootstrap "
    f"interval over seeds and tokens]; Δ: paired difference to `{reference}`. Two-stage splits: "
    "NAVSIM's aggregate (the mean of the groups' G), interval over seeds and groups.",
    "",
  ]
  for split in dict.fromkeys(r["split"] for r in rows):
    lines += [
      f"## {split}",
      "",
      f"| row | {metric_name} | Δ | " + " | ".join(SHORT.get(c, c) for c in subs) + " | about |",
      "|---|---|---|" + "---|" * len(subs) + "---|",
    ]
    for r in (r for r in rows if r["split"] == split):
      cells = [r["score"].format(), r["diff"].format() if r["diff"] else "-"]
      cells += [f"{100 * r[c].mean:.1f}" if c in r else "-" for c in subs]
      lines.append(f"| {r['row']} | " + " | ".join(cells) + f" | {ROWS[r['row']].about} |")
    lines.append("")
    lines += _family_lines(split, [r for r in rows if r["split"] == split], metric_name)
  (sweep.out / "table.md").write_text("\n".join(lines))
  families = list(dict.fromkeys(f for r in rows for f in r["families"]))
  with open(sweep.out / "table.csv", "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(
      ["split", "row", "seeds", "units", "score", "score_low", "score_high"]
      + ["diff", "diff_low", "diff_high"]
      + [x for c in subs for x in (c, f"{c}_low", f"{c}_high")]
      + [f"scenario_{f}{x}" for f in families for x in ("", "_low", "_high", "_tokens")]
    )
    for r in rows:
      d: Interval | None = r["diff"]
      writer.writerow(
        [r["split"], r["row"], seeds, r["tokens"]]
        + [r["score"].mean, r["score"].low, r["score"].high]
        + ([d.mean, d.low, d.high] if d else ["", "", ""])
        + [x for c in subs for x in ((r[c].mean, r[c].low, r[c].high) if c in r else ("",) * 3)]
        + [x for f in families for x in _family_cells(r["families"].get(f))]
      )
  _plot(rows, sweep.out / "epdms.png", metric_name)
  return sweep.out / "table.md"


def _family_cells(cell) -> tuple:
  if cell is None:
    return ("",) * 4
  interval, n = cell
  return interval.mean, interval.low, interval.high, n


def _family_lines(split: str, rows: list[dict], metric_name: str) -> list[str]:
  """table.md's per-family table of a split (none without scenario labels)."""
  families = list(dict.fromkeys(f for r in rows for f in r["families"]))
  if not families:
    return []
  counts = {f: next(r["families"][f][1] for r in rows if f in r["families"]) for f in families}
  lines = [
    f"### {split} by scenario family ({metric_name} of each family's tokens)",
    "",
    "| row | " + " | ".join(f"{f} ({counts[f]} tokens)" for f in families) + " |",
    "|---|" + "---|" * len(families),
  ]
  for r in rows:
    cells = [r["families"][f][0].format() if f in r["families"] else "-" for f in families]
    lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
  return [*lines, ""]


def _plot(rows: list[dict], path: pathlib.Path, metric_name: str) -> None:
  splits = list(dict.fromkeys(r["split"] for r in rows))
  fig = Figure(figsize=(3.2 + 0.9 * len(rows) / max(len(splits), 1), 3.4), layout="constrained")
  axes = fig.subplots(1, len(splits), squeeze=False)[0]
  for ax, split in zip(axes, splits, strict=True):
    mine = [r for r in rows if r["split"] == split]
    mean = np.array([100 * r["score"].mean for r in mine])
    err = np.array(
      [
        [100 * (r["score"].mean - r["score"].low) for r in mine],
        [100 * (r["score"].high - r["score"].mean) for r in mine],
      ]
    )
    ax.bar(range(len(mine)), mean, yerr=err, capsize=3, color="#4c72b0")
    ax.set_xticks(range(len(mine)), [r["row"] for r in mine], rotation=30, ha="right")
    ax.set_title(split, fontsize=9)
    ax.set_ylabel(f"{metric_name} x 100 (95 % interval)")
  fig.savefig(path, dpi=110)


# ---------------------------------------------------------------------------------------------
# Command line


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m drivefuture_jax.runs.ablate",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--config", required=True, help="base config file[:variant]")
  parser.add_argument("--rows", default="demo", help=f"rows and presets ({', '.join(PRESETS)})")
  parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
  parser.add_argument("--splits", default="", help="evaluation splits (default data.test_split)")
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--metric", choices=sorted(METRICS), default="epdms")
  parser.add_argument("--workers", type=int, default=1, help="metric-cache processes")
  parser.add_argument("--table-only", action="store_true", help="only rewrite the table")
  parser.add_argument("--no-progress", action="store_true")
  args, rest = parser.parse_known_args(argv)
  overrides, unknown = split_overrides(rest)
  if unknown:
    parser.error(f"unrecognized arguments: {' '.join(unknown)}")
  try:
    config = load_config(args.config, overrides)
    sweep = Sweep(
      config=config,
      rows=tuple(resolve_rows(args.rows)),
      seeds=tuple(range(args.seeds)),
      splits=tuple(s for s in args.splits.split(",") if s) or (config.data.test_split,),
      out=args.out,
      metric=args.metric,
      workers=args.workers,
    )
    sweep.out.mkdir(parents=True, exist_ok=True)
    table = (
      write_table(sweep) if args.table_only else run_sweep(sweep, progress=not args.no_progress)
    )
  except (NavsimDataError, ValueError, KeyError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(table.read_text())
  return 0


if __name__ == "__main__":
  sys.exit(main())
