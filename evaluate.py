"""Evaluates DriveFuture, a baseline, or given trajectories with NAVSIM's PDMS / EPDMS.

  python evaluate.py --split navtest --workdir runs/navtrain [--metric pdms] [--config.a.b=value]
  python evaluate.py --split navtest --checkpoint runs/navtrain/checkpoints/12000
  python evaluate.py --split synthetic_test --baseline constant_velocity --config configs/demo.py
  python evaluate.py --split synthetic_test --workdir RUN --scorer SCORER_RUN
      [--scorer-candidates proposals|proposals+vocab]
  python evaluate.py --split synthetic_test --scorer SCORER_RUN    (the scorer alone)
  python evaluate.py --split SPLIT --predictions FILE --metric {pdms,epdms} --output DIR

SPLIT is a split name, or a path to a split YAML: ours (drivefuture_jax/splits/), one flat file with
`data_split:` and NAVSIM's SceneFilter fields, or NAVSIM's train_test_split / scene_filter YAML.
Split tokens without a prediction and predictions for other tokens are reported on stderr.
Model and baseline runs write scores.csv, summary.json, proposals.npz, submission.pkl and plots/
into --output (default <workdir>/eval/<split>_<metric>, or
$NAVSIM_EXP_ROOT/evaluations/<baseline>/<split>_<metric>).
`--scorer SCORER_RUN` (a `train.py --config configs/scorer_demo.py` run) picks each scene's
trajectory with the learned GTRS-Dense scorer instead of the medoid; proposals.npz then keeps
every proposal's selection score, and the default --output is
<workdir>/eval/<split>_<metric>_scorer_<scorer folder name>_<candidates>. `--scorer` without
--workdir/--checkpoint evaluates the scorer alone, GTRS-Dense as a planner: each scene's best
inference-vocabulary entry (candidates "vocab"), output <scorer run>/eval/<split>_<metric>_vocab.
`--config FILE[:variant]` and `--config.a.b=value` overrides work as in train.py (a trained run's
own config.json is the default). Reads OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT and NAVSIM_EXP_ROOT.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from pathlib import Path

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.metrics.pdm.split_scoring import (
  METRICS,
  coverage_warnings,
  load_predictions,
  score_predictions,
)
from drivefuture_jax.runs.configs import (
  apply_overrides,
  load_config,
  load_run_config,
  split_overrides,
)
from drivefuture_jax.runs.evaluation import BASELINES, evaluate_planner
from drivefuture_jax.runs.restore import resolve_checkpoint
from drivefuture_jax.runs.scorer_training import default_candidates, scorer_run_config
from drivefuture_jax.scorer.select import CANDIDATES
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.compile_cache import enable_compilation_cache

DEFAULT_CONFIG = "configs/navtrain.py"


def build_parser() -> argparse.ArgumentParser:
  """The parser: scoring options plus one group per source of trajectories."""
  parser = argparse.ArgumentParser(
    prog="evaluate.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument(
    "--split",
    required=True,
    help="split name, or a split YAML: ours, flat (data_split + SceneFilter fields), or NAVSIM's",
  )
  parser.add_argument("--metric", choices=sorted(METRICS), default="epdms")
  parser.add_argument(
    "--output",
    type=Path,
    default=None,
    help="folder for scores.csv etc. (needed with --predictions)",
  )
  parser.add_argument(
    "--workers",
    type=int,
    default=None,
    help="metric-cache processes (default: the CPUs this process may use, fewer for a few "
    "scenes: 1 per 128 caches to build)",
  )
  parser.add_argument(
    "--human-filter",
    choices=("post_fix", "pre_fix", "off"),
    default="post_fix",
    help="v2 human filter: NAVSIM >= 2.2 (post_fix), before the fix (pre_fix), or none",
  )
  parser.add_argument(
    "--traffic",
    choices=("auto", "log_replay", "reactive_idm"),
    default="auto",
    help="background traffic: auto (NAVSIM's: reactive IDM for two-stage splits, log replay "
    "otherwise), or force one (e.g. log_replay to compare)",
  )
  parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
  source = parser.add_argument_group("trajectories (one of)")
  source.add_argument("--predictions", type=Path, help="JSON or submission pickle to score")
  source.add_argument("--workdir", type=Path, help="training run: its latest checkpoint")
  source.add_argument("--checkpoint", type=Path, help="<workdir>/checkpoints/<step>")
  source.add_argument("--baseline", choices=BASELINES, help="a baseline planner instead")
  model = parser.add_argument_group("model and baselines")
  model.add_argument(
    "--config", help="config file[:variant] (default: the run's config.json, or navtrain's)"
  )
  model.add_argument("--batch-size", type=int, default=8, help="scenes per sampler call")
  model.add_argument("--num-plots", type=int, default=4, help="BEV plots to write")
  model.add_argument(
    "--scorer",
    type=Path,
    help="scorer run: select with the learned scorer, not the medoid; alone: plan with it",
  )
  model.add_argument(
    "--scorer-candidates",
    choices=CANDIDATES,
    default=None,
    help="what the scorer picks among (default: the scorer run's scorer.candidates; 'vocab' "
    "without a planner)",
  )
  return parser


def _config(args, overrides):
  """--config FILE, else the run's config.json, else configs/navtrain.py; then the overrides."""
  if args.config is not None:
    return load_config(args.config, overrides)
  if args.scorer is not None and args.workdir is None and args.checkpoint is None:
    config = scorer_run_config(args.scorer)  # the scorer alone: its own data settings
    apply_overrides(config, overrides)
    return config
  if args.workdir is not None or args.checkpoint is not None:
    config = load_run_config(resolve_checkpoint(args.workdir, args.checkpoint)[0])
    # Sampler settings are inference-only: those added since the run was trained take their
    # defaults, so that they can be set on an older run.
    defaults = load_config(DEFAULT_CONFIG).sampler
    with config.unlocked():
      for key, value in defaults.items():
        if key not in config.sampler:
          config.sampler[key] = value
    apply_overrides(config, overrides)
    return config
  return load_config(DEFAULT_CONFIG, overrides)


def _traffic(args) -> str | None:
  return None if args.traffic == "auto" else args.traffic


def _score_file(args) -> dict:
  """`--predictions FILE`: scores the trajectories in the file."""
  return score_predictions(
    args.split,
    load_predictions(args.predictions),
    source=args.predictions,
    metric=args.metric,
    output_dir=args.output,
    workers=args.workers,
    human_filter=args.human_filter,
    progress=not args.no_progress,
    traffic=_traffic(args),
  )


def _scorer_of(args, config) -> tuple[Path | None, str | None]:
  """(scorer run, candidates): --scorer, or `sampler.selection='scorer'` with
  `sampler.scorer_run` (and `sampler.scorer_candidates`) in the config."""
  s = config.sampler
  if args.scorer is not None or s.get("selection", "medoid") != "scorer":
    return args.scorer, args.scorer_candidates
  if args.baseline:
    raise ValueError(
      "sampler.selection='scorer' selects among a model's proposals, not a baseline's"
    )
  if not s.get("scorer_run", ""):
    raise ValueError(
      "sampler.selection='scorer' needs the scorer: --config.sampler.scorer_run=RUN (a "
      "`train.py --config configs/scorer_demo.py` run) or --scorer RUN"
    )
  return Path(s.scorer_run), args.scorer_candidates or (s.get("scorer_candidates", "") or None)


def _run_planner(args, overrides) -> dict:
  config = _config(args, overrides)
  scorer, candidates = _scorer_of(args, config)
  name = f"{pathlib.Path(str(args.split)).stem}_{args.metric}"
  output = args.output
  if output is None:
    if args.baseline:
      output = NavsimPaths.from_env().require_exp() / "evaluations" / args.baseline / name
    elif scorer is not None and args.workdir is None and args.checkpoint is None:
      output = scorer / "eval" / f"{name}_vocab"
    else:
      if scorer is not None:
        chosen = candidates or default_candidates(scorer)
        name += f"_scorer_{scorer.resolve().name}_{chosen.replace('+', '_')}"
      output = resolve_checkpoint(args.workdir, args.checkpoint)[0] / "eval" / name
  return evaluate_planner(
    config,
    args.split,
    output,
    workdir=args.workdir,
    checkpoint=args.checkpoint,
    baseline=args.baseline,
    metric=args.metric,
    batch_size=args.batch_size,
    num_plots=args.num_plots,
    workers=args.workers,
    human_filter=args.human_filter,
    traffic=_traffic(args),
    progress=not args.no_progress,
    scorer=scorer,
    scorer_candidates=candidates,
  )


def main(argv: list[str] | None = None) -> int:
  """Parses the arguments and dispatches on the source of the trajectories.

  Returns:
    Exit status (0 ok, 2 bad arguments or data).
  """
  parser = build_parser()
  args, unknown = parser.parse_known_args(argv)
  overrides, rest = split_overrides(unknown)
  if rest:
    parser.error(f"unrecognized arguments: {' '.join(rest)}")
  sources = [s for s in ("predictions", "workdir", "checkpoint", "baseline") if getattr(args, s)]
  alone = args.scorer is not None and not sources
  if len(sources) != 1 and not (set(sources) == {"workdir", "checkpoint"}) and not alone:
    parser.error(
      "give exactly one of --predictions, --workdir/--checkpoint, --baseline (or --scorer alone)"
    )
  if args.predictions is not None and args.output is None:
    parser.error("--predictions needs --output DIR")
  if args.scorer and (args.predictions or args.baseline):
    parser.error("--scorer selects among a trained planner's proposals, or plans alone")
  if alone and args.scorer_candidates not in (None, "vocab"):
    parser.error(
      f"--scorer-candidates {args.scorer_candidates} chooses among a planner's proposals: give "
      "--workdir/--checkpoint (the scorer alone takes 'vocab')"
    )
  if args.scorer_candidates and not args.scorer:
    parser.error("--scorer-candidates needs --scorer SCORER_RUN")
  # Planners and the reactive traffic of two-stage scoring are jitted: reuse their programs.
  enable_compilation_cache()
  try:
    summary = _score_file(args) if args.predictions is not None else _run_planner(args, overrides)
  except (NavsimDataError, CheckpointError, ValueError, KeyError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  keys = ("split", "metric", "tokens", "valid", "failed", "missing_predictions")
  shown = {k: summary.get(k) for k in (*keys, "unused_predictions", "score")}
  if "planner" in summary:
    shown["planner"] = summary["planner"]
    shown["output"] = str(pathlib.Path(summary["outputs"]["scores"]).parent)
  if "scorer" in summary:
    shown["scorer"] = summary["scorer"]["run"]
    shown["scorer_candidates"] = summary["scorer"]["candidates"]
  print(json.dumps(shown, indent=2))
  # Repeated under the summary: the warnings printed at the start may have scrolled away.
  for line in coverage_warnings(summary, args.predictions):
    print(line, file=sys.stderr)
  return 0


if __name__ == "__main__":
  sys.exit(main())
