"""The end-to-end demo on the synthetic world: generate, train, evaluate, report.

  python -m drivefuture_jax.runs.demo --out runs/demo [--logs 8] [--epochs 60]

Steps (each skipped when its output exists, so a rerun continues):
  1. a synthetic world in NAVSIM's formats under OUT/world (logs, sensor blobs, maps, splits);
  2. training of configs/demo.py on synthetic_train (feature cache first, then the trajectory
     statistics of its split, design choice 4) -> OUT/train;
  3. evaluation on synthetic_test: DriveFuture with PFG, the same model with PFG off, and the
     constant-velocity, kinematic and human baselines -> OUT/eval/<name>;
  4. OUT/report.md with the score table, the training curve, the guidance schedule and BEV plots.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

from matplotlib.figure import Figure

from drivefuture_jax import viz
from drivefuture_jax.data.synthetic import generate
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import apply_overrides, load_config, load_run_config
from drivefuture_jax.runs.evaluation import evaluate_planner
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


def run_demo(out: pathlib.Path, *, logs: int, epochs: int, seed: int, overrides=()) -> pathlib.Path:
  """Runs every step and returns the report's path."""
  out = out.resolve()
  world = out / "world"
  enable_compilation_cache()
  t0 = time.perf_counter()
  if not (world / "openscene" / "navsim_logs").is_dir():
    _log(f"1/4 generating the synthetic world ({logs} logs) in {world}")
    generate(world, num_logs=logs, seed=seed, workers=2)
  os.environ.update(
    OPENSCENE_DATA_ROOT=str(world / "openscene"),
    NUPLAN_MAPS_ROOT=str(world / "maps"),
    NAVSIM_EXP_ROOT=str(world / "exp"),
  )
  config = load_config("configs/demo.py", [f"train.epochs={epochs}", *overrides])
  workdir = out / "train"
  _log(f"2/4 training configs/demo.py for {epochs} epochs in {workdir}")
  train(config, workdir)
  runs = {
    "DriveFuture (PFG)": dict(workdir=workdir, config=None),
    "DriveFuture, PFG off": dict(workdir=workdir, config=["sampler.use_dspcfg=False"]),
    "constant velocity": dict(baseline="constant_velocity"),
    "kinematic (constant acceleration)": dict(baseline="kinematic"),
    "human": dict(baseline="human"),
  }
  summaries = {}
  for i, (name, run) in enumerate(runs.items()):
    _log(f"3/4 evaluating {name} on synthetic_test ({i + 1}/{len(runs)})")
    slug = name.split(" (")[0].replace(", ", "_").replace(" ", "_").lower()
    if "workdir" in run:
      cfg = load_run_config(workdir)
      apply_overrides(cfg, run["config"] or ())
      summaries[name] = evaluate_planner(
        cfg,
        "synthetic_test",
        out / "eval" / slug,
        workdir=workdir,
        num_plots=3 if run["config"] is None else 0,
      )
    else:
      summaries[name] = evaluate_planner(
        config, "synthetic_test", out / "eval" / slug, baseline=run["baseline"], num_plots=0
      )
  _log("4/4 writing the report")
  report = write_report(out, summaries, workdir, config, seconds=time.perf_counter() - t0)
  _log(f"done in {time.perf_counter() - t0:.0f} s: {report}")
  return report


def write_report(
  out: pathlib.Path, summaries: dict, workdir: pathlib.Path, config, *, seconds: float
) -> pathlib.Path:
  """report.md: the score table, the training curve, the guidance schedule and BEV plots."""
  figs = out / "figures"
  figs.mkdir(parents=True, exist_ok=True)
  records = read_metrics(workdir)
  fig = Figure(figsize=(6, 3.2))
  ax = fig.subplots()
  steps = [r["step"] for r in records]
  for key in ("plan", "bev"):
    ax.plot(steps, [r[key] for r in records], label=f"L_{key}")
  ax.set_xlabel("step")
  ax.set_yscale("log")
  ax.legend()
  ax.set_title("training losses")
  fig.tight_layout()
  fig.savefig(figs / "training.png", dpi=110)
  fig = viz.plot_guidance_schedule(build.guidance_schedule(config))
  fig.savefig(figs / "guidance_schedule.png", dpi=110)

  lines = [
    "# DriveFuture demo on the synthetic world",
    "",
    f"Split `synthetic_test`, EPDMS (NAVSIM v2 scoring, post-fix human filter). Config "
    f"`configs/demo.py`, {config.train.epochs} epochs; whole demo {seconds / 60:.1f} min.",
    "",
    "| planner | tokens | " + " | ".join(short for _, short in COLUMNS) + " |",
    "|---|---|" + "---|" * len(COLUMNS),
  ]
  for name, s in summaries.items():
    means = s.get("means", {})
    cells = [f"{100 * means[k]:.1f}" if k in means else "-" for k, _ in COLUMNS]
    lines.append(f"| {name} | {s['valid']}/{s['tokens']} | " + " | ".join(cells) + " |")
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
  ap.add_argument("--logs", type=int, default=8, help="train + test logs of the world")
  ap.add_argument("--epochs", type=int, default=60)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("overrides", nargs="*", help="config overrides a.b=value")
  args = ap.parse_args(argv)
  run_demo(args.out, logs=args.logs, epochs=args.epochs, seed=args.seed, overrides=args.overrides)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
