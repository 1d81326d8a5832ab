"""The end-to-end demo on the synthetic world: generate, train, evaluate, report.

  python -m drivefuture_jax.runs.demo --out runs/demo [--logs 32] [--epochs 20] [--scorer]

Steps (each skipped when its output exists, so a rerun continues):
  1. a synthetic world in NAVSIM's formats under OUT/world (logs, sensor blobs, maps, splits);
  2. training of configs/demo.py on synthetic_train (feature cache first, then the trajectory
     statistics of its split, design choice 4), once with the paper's camera perception ->
     OUT/train and once with ground-truth BEV rasters (`model.perception=bev_raster`, privileged
     perception for analysis) -> OUT/train_bev_raster;
  3. evaluation on synthetic_test: each model with PFG and with PFG off, and the
     constant-velocity, kinematic and human baselines -> OUT/eval/<name>; each model with PFG on
     training scenes too: as many training logs as the test split has, evenly spaced
     (OUT/world/splits/synthetic_train_sample.yaml) -> OUT/eval_train/<name>;
  4. OUT/report.md with the score tables (EPDMS with 95 % intervals, sub-scores, the proposals'
     endpoint spread against the human one), the training curves, the guidance schedule and BEV
     plots.
With `--scorer` (a second, longer command; the steps above are reused when done), also:
  5. the demo-size GTRS-Dense scorer (configs/scorer_demo.py) trained on the world -> OUT/scorer;
  6. on synthetic_test and synthetic_hard_two_stage: DriveFuture with the medoid, DriveFuture with
     the scorer over its proposals (the paper's algorithm), over proposals and vocabulary (GTRS's),
     and the scorer alone over its vocabulary -> OUT/eval_scorer/<split>/<name>;
  7. a "learned scorer" section in report.md: EPDMS with 95 % bootstrap intervals (over tokens;
     over the two-stage groups for the two-stage split) and the paired difference to the medoid.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import numpy as np
import yaml
from matplotlib.figure import Figure

from drivefuture_jax import viz
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.metrics.intervals import bootstrap_interval, paired_difference
from drivefuture_jax.metrics.pdm.split_scoring import unit_scores
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import apply_overrides, load_config, load_run_config
from drivefuture_jax.runs.evaluation import evaluate_planner
from drivefuture_jax.runs.scorer_training import train_scorer_run
from drivefuture_jax.runs.training import train
from drivefuture_jax.training.compile_cache import enable_compilation_cache
from drivefuture_jax.training.logging import read_metrics

COLUMNS = [
  ("no_at_fault_collisions", "NC"),
  ("drivable_area_compliance", "DAC"),
  ("driving_direction_compliance", "DDC"),
  ("traffic_light_compliance", "TLC"),
  ("ego_progress", "EP"),
  ("time_to_collision_within_bound", "TTC"),
  ("lane_keeping", "LK"),
  ("history_comfort", "HC"),
  ("two_frame_extended_comfort", "EC"),
  ("score", "EPDMS"),
]


def _log(msg: str) -> None:
  print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


SCORER_SPLITS = ("synthetic_test", "synthetic_hard_two_stage")
# (name in the report, folder, scorer candidates or None for the medoid, with the planner)
SCORER_ARMS = (
  ("DriveFuture, medoid", "medoid", None, True),
  ("DriveFuture + scorer over its proposals", "scorer_proposals", "proposals", True),
  (
    "DriveFuture + scorer over proposals and vocabulary",
    "scorer_proposals_vocab",
    "proposals+vocab",
    True,
  ),
  ("scorer alone, over its vocabulary", "scorer_vocab", "vocab", False),
)


PERCEPTIONS = ("camera", "bev_raster")
"""The demo trains both: the paper's camera model and the privileged-perception one."""


def training_sample_split(world: pathlib.Path) -> pathlib.Path:
  """A split file of training scenes as many as the test split's: every k-th log of
  synthetic_train, as many logs as synthetic_test has (the training scenes' score then costs what
  the test scenes' does), with synthetic_train's filter. Written to
  `world/splits/synthetic_train_sample.yaml`; returns its path."""
  paths = NavsimPaths.of_world(world)
  train = resolve_split("synthetic_train", paths)
  logs = sorted(p.stem for p in paths.navsim_logs(train.data_split).glob("*.pkl"))
  wanted = len(list(paths.navsim_logs("synthetic_test").glob("*.pkl")))
  if not logs or not wanted:
    raise ValueError(
      f"{world} has no synthetic_train or synthetic_test logs: generate the world again "
      "(delete it; the demo writes a new one)"
    )
  f = train.scene_filter
  fields = {
    "name": "synthetic_train_sample",
    "data_split": train.data_split,
    "scene_filter": {
      "num_history_frames": f.num_history_frames,
      "num_future_frames": f.num_future_frames,
      "frame_interval": f.frame_interval,
      "has_route": f.has_route,
      "log_names": logs[:: max(1, len(logs) // wanted)][:wanted],
    },
  }
  path = world / "splits" / "synthetic_train_sample.yaml"
  path.write_text(yaml.safe_dump(fields, sort_keys=False))
  return path


def demo_runs(workdirs: dict[str, pathlib.Path]) -> dict[str, dict]:
  """Report name -> how it is evaluated: each trained model with PFG and with it off, then the
  baselines on the same tokens."""
  runs = {}
  for perception, workdir in workdirs.items():
    runs[f"DriveFuture ({perception})"] = dict(workdir=workdir, config=None)
    runs[f"DriveFuture ({perception}), PFG off"] = dict(
      workdir=workdir, config=["sampler.use_dspcfg=False"]
    )
  runs["constant velocity"] = dict(baseline="constant_velocity")
  runs["kinematic (constant acceleration)"] = dict(baseline="kinematic")
  runs["human"] = dict(baseline="human")
  return runs


def _slug(name: str) -> str:
  return name.replace(" (", "_").replace(")", "").replace(", ", "_").replace(" ", "_").lower()


def run_demo(
  out: pathlib.Path, *, logs: int, epochs: int, seed: int, overrides=(), scorer: bool = False
) -> pathlib.Path:
  """Runs every step (with `scorer`, the learned-scorer steps too) and returns the report."""
  out = out.resolve()
  world = out / "world"
  enable_compilation_cache()
  t0 = time.perf_counter()
  if not (world / "openscene" / "navsim_logs").is_dir():
    _log(f"1/4 generating the synthetic world ({logs} logs) in {world}")
    generate(world, num_logs=logs, seed=seed, workers=2)
  os.environ.update(NavsimPaths.of_world(world).environment())
  workdirs = {}
  for i, perception in enumerate(PERCEPTIONS):
    config = load_config(
      "configs/demo.py",
      [f"train.epochs={epochs}", f"model.perception='{perception}'", *overrides],
    )
    workdirs[perception] = out / ("train" if perception == "camera" else f"train_{perception}")
    _log(
      f"2/4 training configs/demo.py ({perception} perception) for {epochs} epochs in "
      f"{workdirs[perception]} ({i + 1}/{len(PERCEPTIONS)})"
    )
    train(config, workdirs[perception])
  runs = demo_runs(workdirs)
  train_sample = training_sample_split(world)
  summaries, train_summaries = {}, {}
  for i, (name, run) in enumerate(runs.items()):
    _log(f"3/4 evaluating {name} on synthetic_test ({i + 1}/{len(runs)})")
    if "workdir" in run:
      cfg = load_run_config(run["workdir"])
      apply_overrides(cfg, run["config"] or ())
      kw = dict(workdir=run["workdir"], num_plots=3 if run["config"] is None else 0)
      summaries[name] = evaluate_planner(cfg, "synthetic_test", out / "eval" / _slug(name), **kw)
      if run["config"] is None:  # the training scenes beside the test scenes
        _log(f"3/4 evaluating {name} on training scenes ({train_sample.name})")
        train_summaries[name] = evaluate_planner(
          cfg,
          train_sample,
          out / "eval_train" / _slug(name),
          workdir=run["workdir"],
          num_plots=0,
        )
    else:
      summaries[name] = evaluate_planner(
        config, "synthetic_test", out / "eval" / _slug(name), baseline=run["baseline"], num_plots=0
      )
  comparison = run_scorer_comparison(out, workdirs["camera"]) if scorer else None
  _log("4/4 writing the report")
  report = write_report(
    out,
    summaries,
    workdirs,
    config,
    seconds=time.perf_counter() - t0,
    scorer=comparison,
    train_summaries=train_summaries,
  )
  _log(f"done in {time.perf_counter() - t0:.0f} s: {report}")
  return report


def run_scorer_comparison(out: pathlib.Path, workdir: pathlib.Path) -> dict:
  """Trains the demo scorer and evaluates the four arms of `SCORER_ARMS` on `SCORER_SPLITS`.

  Returns:
    split -> arm folder -> evaluation folder (each with summary.json and scores.csv).
  """
  scorer_dir = out / "scorer"
  _log(f"scorer 1/2: training configs/scorer_demo.py in {scorer_dir}")
  train_scorer_run(load_config("configs/scorer_demo.py"), scorer_dir)
  folders = {}
  for split in SCORER_SPLITS:
    folders[split] = {}
    for name, folder, candidates, with_planner in SCORER_ARMS:
      dest = out / "eval_scorer" / split / folder
      folders[split][folder] = dest
      if (dest / "summary.json").exists():
        continue
      _log(f"scorer 2/2: {name} on {split}")
      kw = dict(num_plots=0, scorer=scorer_dir if candidates else None)
      if candidates:
        kw["scorer_candidates"] = candidates
      if with_planner:
        evaluate_planner(load_run_config(workdir), split, dest, workdir=workdir, **kw)
      else:
        evaluate_planner(load_run_config(scorer_dir), split, dest, **kw)
  return folders


def scorer_table(folders: dict) -> list[str]:
  """report.md lines: each arm's EPDMS per split with its interval and the paired difference
  to the medoid (over the units both scored: tokens, or the two-stage groups)."""
  lines = [
    "## Learned scorer (GTRS-Dense)",
    "",
    "EPDMS x 100 [95 % bootstrap interval]; Δ: paired difference to DriveFuture with the "
    "medoid. synthetic_test: over tokens; synthetic_hard_two_stage: NAVSIM's two-stage "
    "aggregate, over its groups. Scorer `configs/scorer_demo.py`, trained on synthetic_train.",
    "",
    "| planner | " + " | ".join(f"{s} | Δ" for s in folders) + " |",
    "|---|" + "---|---|" * len(folders),
  ]
  medoids = [unit_scores(arms["medoid"]) for arms in folders.values()]
  for name, folder, _, _ in SCORER_ARMS:
    cells = []
    for arms, medoid in zip(folders.values(), medoids, strict=True):
      units = unit_scores(arms[folder])
      shared = sorted(set(units) & set(medoid))
      values = np.array([[units[u] for u in shared]])
      reference = np.array([[medoid[u] for u in shared]])
      cells.append(bootstrap_interval(values).format())
      cells.append("-" if folder == "medoid" else paired_difference(values, reference).format())
    lines.append(f"| {name} | " + " | ".join(cells) + " |")
  return [*lines, ""]


def score_table(summaries: dict) -> list[str]:
  """report.md lines: each planner's EPDMS with its 95 % bootstrap interval over the tokens, the
  sub-scores, and the proposals' endpoint spread."""
  lines = [
    "| planner | tokens | EPDMS [95 % interval] | "
    + " | ".join(short for _, short in COLUMNS[:-1])
    + " | spread (m) |",
    "|---|---|---|" + "---|" * len(COLUMNS),
  ]
  for name, s in summaries.items():
    means = s.get("means", {})
    cells = [f"{100 * means[k]:.1f}" if k in means else "-" for k, _ in COLUMNS[:-1]]
    units = unit_scores(pathlib.Path(s["outputs"]["scores"]).parent)
    interval = bootstrap_interval(np.array([list(units.values())])).format()
    spread = s.get("proposal_spread_m")
    spread = "-" if spread is None else f"{spread:.2f}"
    lines.append(
      f"| {name} | {s['valid']}/{s['tokens']} | {interval} | "
      + " | ".join(cells)
      + f" | {spread} |"
    )
  return lines


def write_report(
  out: pathlib.Path,
  summaries: dict,
  workdirs: dict[str, pathlib.Path],
  config,
  *,
  seconds: float,
  scorer: dict | None = None,
  train_summaries: dict | None = None,
) -> pathlib.Path:
  """report.md: the score tables (test, and the training scenes), the training curves, the
  guidance schedule and BEV plots (and, given the scorer comparison's folders, its table)."""
  figs = out / "figures"
  figs.mkdir(parents=True, exist_ok=True)
  fig = Figure(figsize=(6, 3.2))
  ax = fig.subplots()
  for perception, workdir in workdirs.items():
    records = [r for r in read_metrics(workdir) if r.get("split", "train") == "train"]
    steps = [r["step"] for r in records]
    for key in ("plan", "bev"):
      ax.plot(steps, [r[key] for r in records], label=f"L_{key} ({perception})")
  ax.set_xlabel("step")
  ax.set_yscale("log")
  ax.legend(fontsize=7)
  ax.set_title("training losses")
  fig.tight_layout()
  fig.savefig(figs / "training.png", dpi=110)
  fig = viz.plot_guidance_schedule(build.guidance_schedule(config))
  fig.savefig(figs / "guidance_schedule.png", dpi=110)

  human_spread = next(
    (s["human_spread_m"] for s in summaries.values() if "human_spread_m" in s), None
  )
  lines = [
    "# DriveFuture demo on the synthetic world",
    "",
    f"Split `synthetic_test`, EPDMS x 100 (NAVSIM v2 scoring, post-fix human filter) with its 95 % "
    f"bootstrap interval over the tokens. Config `configs/demo.py`, {config.train.epochs} epochs, "
    "trained twice: `camera` is the paper's model; `bev_raster` sees ground-truth BEV rasters "
    "instead (privileged perception, for analysis). Spread: RMS distance of the proposals' "
    "endpoints from their mean, averaged over scenes"
    + (
      f" (the split's human endpoints spread {human_spread:.2f} m: a planner that spreads as "
      "wide has not learnt the scene)."
      if human_spread is not None
      else "."
    )
    + f" Whole demo {seconds / 60:.1f} min.",
    "",
    *score_table(summaries),
  ]
  if train_summaries:
    lines += [
      "",
      "On training scenes (`synthetic_train_sample`: as many logs of synthetic_train as the "
      "test split has, evenly spaced): a planner that does no better here than on "
      "the test scenes is under-trained, not over-fitted.",
      "",
      *score_table(train_summaries),
    ]
  if scorer:
    lines += ["", *scorer_table(scorer)]
  lines += [
    "",
    "![training](figures/training.png)",
    "",
    "![guidance schedule](figures/guidance_schedule.png)",
    "",
  ]
  for name, s in summaries.items():
    for plot in s.get("outputs", {}).get("plots", []):
      rel = os.path.relpath(plot, out)
      lines += [f"{name}: `{pathlib.Path(plot).stem}`", "", f"![bev]({rel})", ""]
  report = out / "report.md"
  report.write_text("\n".join(lines) + "\n")
  (out / "scores.json").write_text(
    json.dumps({n: s.get("means", {}) for n, s in summaries.items()}, indent=2)
  )
  return report


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(
    prog="python -m drivefuture_jax.runs.demo",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/demo"))
  ap.add_argument("--logs", type=int, default=32, help="train + test logs of the world")
  ap.add_argument("--epochs", type=int, default=20)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument(
    "--scorer",
    action="store_true",
    help="also train the demo GTRS-Dense scorer and compare its selections (longer)",
  )
  ap.add_argument("overrides", nargs="*", help="config overrides a.b=value")
  args = ap.parse_args(argv)
  run_demo(
    args.out,
    logs=args.logs,
    epochs=args.epochs,
    seed=args.seed,
    overrides=args.overrides,
    scorer=args.scorer,
  )
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
