"""Command line: `python -m drivefuture_jax.data.synthetic --out DIR --logs N --seed S`.

Writes DIR/openscene (OPENSCENE_DATA_ROOT), DIR/maps (NUPLAN_MAPS_ROOT) and DIR/splits, then
prints a summary with the frames per second and the environment variables to export.
`--scenarios lead_brake,cut_in,...` (or `all`, or `human_violations` for the logs in which the
human breaks a rule) stages scenario families, each split's logs taking them in turn, and writes
DIR/openscene/scenario_labels.json (token -> family).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drivefuture_jax.data.synthetic.generator import generate
from drivefuture_jax.data.synthetic.scenarios import FAMILIES, NAMES, VIOLATIONS, parse_scenarios


def _size(text: str) -> tuple[int, int]:
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError as e:
    raise argparse.ArgumentTypeError(
      f"--image-size wants WIDTHxHEIGHT such as 480x270, got {text!r}"
    ) from e
  if w < 32 or h < 18:
    raise argparse.ArgumentTypeError(f"--image-size {text} is too small (at least 32x18)")
  return w, h


def _scenarios(text: str) -> tuple[str, ...] | None:
  try:
    return parse_scenarios(text)
  except ValueError as e:
    raise argparse.ArgumentTypeError(str(e)) from e


def main(argv: list[str] | None = None) -> int:
  """Parses the arguments and generates the world.

  Args:
    argv: command-line arguments (default: sys.argv[1:]).

  Returns:
    Exit status.
  """
  p = argparse.ArgumentParser(prog="python -m drivefuture_jax.data.synthetic", description=__doc__)
  p.add_argument("--out", required=True, type=Path, help="output root")
  p.add_argument("--logs", type=int, default=8, help="train + test logs")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--image-size", type=_size, default=(480, 270), help="WIDTHxHEIGHT")
  p.add_argument("--frames-per-log", type=int, default=40, help="2 Hz frames per log")
  p.add_argument("--hard-logs", type=int, default=None, help="default max(1, logs // 4)")
  p.add_argument(
    "--test-logs", type=int, default=None, help="test logs among --logs (default a quarter)"
  )
  p.add_argument("--two-stage-groups", type=int, default=3, help="stage-1 scenes per hard log")
  p.add_argument("--two-stage-pairs", type=int, default=3, help="stage-2 pairs per stage-1 scene")
  p.add_argument("--workers", type=int, default=1, help="processes writing logs in parallel")
  p.add_argument(
    "--scenarios",
    type=_scenarios,
    default=None,
    help=f"scenario families ({', '.join(NAMES)}; all = {','.join(FAMILIES)}; human_violations "
    f"= {','.join(VIOLATIONS)}); default: the plain world",
  )
  a = p.parse_args(argv)
  try:
    summary = generate(
      a.out,
      num_logs=a.logs,
      seed=a.seed,
      image_size=a.image_size,
      frames_per_log=a.frames_per_log,
      num_hard_logs=a.hard_logs,
      groups_per_log=a.two_stage_groups,
      pairs_per_group=a.two_stage_pairs,
      workers=a.workers,
      scenarios=a.scenarios,
      num_test_logs=a.test_logs,
    )
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(json.dumps(summary, indent=2))
  root = a.out.resolve()
  print(f"export OPENSCENE_DATA_ROOT={root / 'openscene'} NUPLAN_MAPS_ROOT={root / 'maps'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
