"""Evaluates DriveFuture, a baseline, or given trajectories with NAVSIM's PDMS / EPDMS.

  python evaluate.py --split navtest --workdir runs/navtrain [--metric pdms] [--config.a.b=value]
  python evaluate.py --split navtest --checkpoint runs/navtrain/checkpoints/12000
  python evaluate.py --split synthetic_test --baseline constant_velocity --config configs/demo.py
  python evaluate.py --split SPLIT --predictions FILE --metric {pdms,epdms} --output DIR

SPLIT is a split name, or a path to a split YAML: ours (drivefuture_jax/splits/), one flat file with
`data_split:` and NAVSIM's SceneFilter fields, or NAVSIM's train_test_split / scene_filter YAML.
Split tokens without a prediction and predictions for other tokens are reported on stderr.
Model and baseline runs write scores.csv, summary.json, proposals.npz, submission.pkl and plots/
into --output (default <workdir>/eval/<split>_<metric>, or
$NAVSIM_EXP_ROOT/evaluations/<baseline>/<split>_<metric>).
`--config FILE` and `--config.a.b=value` overrides work as in train.py (a trained run's own
config.json is the default). Reads OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT and NAVSIM_EXP_ROOT.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from pathlib import Path

from drivefuture_jax.data.navsim import NavsimDataError
from drivefuture_jax.metrics.pdm import split_scoring

ROOT = pathlib.Path(__file__).resolve().parent


def build_parser() -> argparse.ArgumentParser:
  """The parser: shared scoring options plus one group per source of trajectories."""
  parser = argparse.ArgumentParser(
    prog="evaluate.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  split_scoring.add_scoring_arguments(parser)
  parser.set_defaults(output=None)
  for action in parser._actions:
    if action.dest == "output":
      action.required = False
  source = parser.add_argument_group("trajectories (one of)")
  source.add_argument("--predictions", type=Path, help="JSON or submission pickle to score")
  source.add_argument("--workdir", type=Path, help="training run: its latest checkpoint")
  source.add_argument("--checkpoint", type=Path, help="<workdir>/checkpoints/<step>")
  from drivefuture_jax.runs.evaluation import BASELINES

  source.add_argument("--baseline", choices=BASELINES, help="a baseline planner instead")
  model = parser.add_argument_group("model and baselines")
  model.add_argument("--config", type=Path, help="config file (default: the run's config.json)")
  model.add_argument("--batch-size", type=int, default=8, help="scenes per sampler call")
  model.add_argument("--num-plots", type=int, default=4, help="BEV plots to write")
  return parser


def _config(args, overrides):
  from drivefuture_jax.runs.configs import apply_override, load_config
  from drivefuture_jax.runs.evaluation import load_config_json, resolve_checkpoint

  if args.config is not None:
    config = load_config(args.config)
  elif args.workdir is not None or args.checkpoint is not None:
    config = load_config_json(resolve_checkpoint(args.workdir, args.checkpoint)[0])
  else:
    config = load_config(ROOT / "configs" / "navtrain.py")
  for item in overrides:
    key, _, raw = item[len("--config.") :].partition("=")
    apply_override(config, key, raw)
  return config


def main(argv: list[str] | None = None) -> int:
  """Parses the arguments and dispatches on the source of the trajectories.

  Returns:
    Exit status (0 ok, 2 bad arguments or data).
  """
  parser = build_parser()
  args, unknown = parser.parse_known_args(argv)
  overrides = [u for u in unknown if u.startswith("--config.")]
  rest = [u for u in unknown if not u.startswith("--config.")]
  if rest:
    parser.error(f"unrecognized arguments: {' '.join(rest)}")
  sources = [s for s in ("predictions", "workdir", "checkpoint", "baseline") if getattr(args, s)]
  if len(sources) != 1 and not (set(sources) == {"workdir", "checkpoint"}):
    parser.error("give exactly one of --predictions, --workdir/--checkpoint, --baseline")
  from drivefuture_jax.training.checkpointing import CheckpointError
  from drivefuture_jax.training.compile_cache import enable_compilation_cache

  # Planners and the reactive traffic of two-stage scoring are jitted: reuse their programs.
  enable_compilation_cache()
  try:
    if args.predictions is not None:
      if args.output is None:
        parser.error("--predictions needs --output DIR")
      summary = split_scoring.run_from_predictions(args)
    else:
      summary = _run_planner(args, overrides)
  except (NavsimDataError, CheckpointError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  keys = ("split", "metric", "tokens", "valid", "failed", "missing_predictions")
  shown = {k: summary.get(k) for k in (*keys, "unused_predictions", "score")}
  if "planner" in summary:
    shown["planner"] = summary["planner"]
    shown["output"] = str(pathlib.Path(summary["outputs"]["scores"]).parent)
  print(json.dumps(shown, indent=2))
  # Repeated under the summary: the warnings printed at the start may have scrolled away.
  for line in split_scoring.coverage_warnings(summary, args.predictions):
    print(line, file=sys.stderr)
  return 0


def _run_planner(args, overrides) -> dict:
  from drivefuture_jax.data.navsim import NavsimPaths
  from drivefuture_jax.runs.evaluation import evaluate as evaluate_planner
  from drivefuture_jax.runs.evaluation import resolve_checkpoint
  from drivefuture_jax.metrics.pdm.caching import default_workers

  config = _config(args, overrides)
  name = f"{pathlib.Path(str(args.split)).stem}_{args.metric}"
  output = args.output
  if output is None:
    if args.baseline:
      output = NavsimPaths.from_env().require_exp() / "evaluations" / args.baseline / name
    else:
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
    workers=args.workers or default_workers(),
    human_filter=args.human_filter,
    traffic=None if args.traffic == "auto" else args.traffic,
    progress=not args.no_progress,
  )


if __name__ == "__main__":
  sys.exit(main())
