"""Benchmark of the PDM scorer: scoring 100 proposals of one scene and building one cache.

Scenes are synthetic straight roads with a few agents and a red light. Run:
`python bench/scorer.py [--repeats N]`; it prints
`reactive: <ms> ms per 100 proposals, <ms> ms per rollout` (the reactive IDM traffic of two-stage
scoring, about 20 simulated vehicles, steady state), the same over the first pass (which
compiles), `reactive curved: <ms> ms per 100 proposals, <ms> ms per rollout` (7 vehicles on
circular arcs with a vertex every metre, as the lane connectors of intersections, about 100 path
segments each) and then, as the last line,
`scorer: <ms> ms per 100 proposals, <ms> ms per scene cache`. The speed against NAVSIM's own
code is measured where NAVSIM runs, by `tools/navsim_diff.py`.

`--reference [REV]` also times the scorer as of git revision REV (default: the last revision
before the vectorised simulation and collision checks), alternating fresh processes of both for
`--rounds` rounds, and reports best and median of each and their ratios; the last line then
holds the best figures of the working tree.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BASELINE_REV = "b7d411ad20ed7b30831c1b2127507757fb8f924e"
RESULT = "scorer: {:.1f} ms per 100 proposals, {:.1f} ms per scene cache"


def _agents(rng):
  out = []
  for i in range(30):
    lane = rng.integers(0, 2)
    out.append(
      dict(
        x=float(rng.uniform(-40, 120)),
        y=0.0 if lane == 0 else 3.5,
        heading=0.0 if lane == 0 else float(np.pi),
        vx=float(rng.uniform(0, 12)) * (1 - 2 * lane),
        track_id=f"t{i}",
        name="vehicle" if i % 5 else "pedestrian",
      )
    )
  return out


def _cache_builder():
  """The module that builds one scene's metric cache, by its name in the imported revision."""
  try:
    from drivefuture_jax.metrics.pdm import cache_builder
  except ImportError:  # revisions before the rename (the --reference baseline is one)
    from drivefuture_jax.metrics.pdm import builder as cache_builder
  return cache_builder


def measure(repeats: int) -> tuple[float, float]:
  """(ms per 100 proposals, ms per scene cache) of the importable `drivefuture_jax`."""
  from drivefuture_jax.metrics.pdm import scorer, toy_scene

  cache_builder = _cache_builder()

  rng = np.random.default_rng(0)
  inputs = [
    toy_scene.straight_road_inputs(
      agents=_agents(rng), red_light_x=(60.0, 65.0), intersection_x=(60.0, 80.0), token=f"{i:016x}"
    )
    for i in range(repeats)
  ]
  cache_builder.build_metric_cache(inputs[0])  # warm-up
  t0 = time.perf_counter()
  caches = [cache_builder.build_metric_cache(x) for x in inputs]
  build_ms = (time.perf_counter() - t0) / len(inputs) * 1e3
  t = np.arange(1, 9) * 0.5
  speeds = rng.uniform(0, 14, 100)
  lat = rng.uniform(-3, 4, 100)
  poses = np.stack([speeds[:, None] * t, lat[:, None] * np.minimum(t, 1.0), np.zeros((100, 8))], -1)
  cfg = scorer.ScorerConfig()
  scorer.score(caches[0], poses, config=cfg)  # warm-up
  t0 = time.perf_counter()
  for c in caches:
    scorer.score(c, poses, config=cfg)
  score_ms = (time.perf_counter() - t0) / len(caches) * 1e3
  return score_ms, build_ms


def measure_reactive(repeats: int) -> dict[str, float]:
  """Timings in ms of `reactive.simulate` (the traffic alone) on the benchmark scenes.

  Keys: proposals (100 rollouts at once), rollout (one rollout, the common case in evaluation),
  first_proposals and first_rollout (the same per call over the first pass, which compiles).
  """
  from drivefuture_jax.metrics.pdm import reactive, scorer, toy_scene

  cache_builder = _cache_builder()

  rng = np.random.default_rng(1)
  caches = [
    cache_builder.build_metric_cache(
      toy_scene.straight_road_inputs(agents=_agents(rng), token=f"{i:016x}")
    )
    for i in range(repeats)
  ]
  t = np.arange(1, 9) * 0.5
  speeds = rng.uniform(0, 14, 100)
  lat = rng.uniform(-3, 4, 100)
  poses = np.stack([speeds[:, None] * t, lat[:, None] * np.minimum(t, 1.0), np.zeros((100, 8))], -1)
  states = [scorer.simulate_poses(c, poses) for c in caches]

  def per_call(rows, rounds=1):
    t0 = time.perf_counter()
    for _ in range(rounds):
      for c, s in zip(caches, states, strict=True):
        reactive.simulate(c, s[rows])
    return (time.perf_counter() - t0) / (rounds * len(caches)) * 1e3

  # The first pass compiles a program per padded shape the scenes need (a few here).
  out = {"first_proposals": per_call(slice(None)), "first_rollout": per_call(slice(0, 1))}
  out["proposals"] = per_call(slice(None))
  out["rollout"] = per_call(slice(0, 1), rounds=5)
  return out


def _curved_cache(rng, token):
  """Synthetic cache: 7 IDM vehicles on 3 crossing arcs of 100 m with a vertex every metre."""
  from drivefuture_jax.metrics.pdm import reactive
  from drivefuture_jax.metrics.pdm.toy_scene import idm_only_cache

  lanes = []
  for _ in range(3):
    radius = rng.uniform(25, 60) * rng.choice([-1.0, 1.0])
    h0 = rng.uniform(-np.pi, np.pi)
    h = h0 + (np.arange(0.0, 101.0, 1.0) - 50.0) / radius
    c = rng.uniform(-8, 8, 2)
    lanes.append(
      np.stack(
        [c[0] + radius * (np.sin(h) - np.sin(h0)), c[1] - radius * (np.cos(h) - np.cos(h0)), h], -1
      )
    )
  boxes, paths, prog, speed = [], [], [], []
  for k in range(7):
    lane = lanes[k % 3]
    cum = reactive._arc(lane[:, :2])
    s = rng.uniform(20, 90)
    boxes.append([*(np.interp(s, cum, lane[:, j]) for j in range(3)), 4.5, 2.0])
    paths.append(lane)
    prog.append(s)
    speed.append(rng.uniform(0, 12))
  return idm_only_cache(token, boxes, paths, prog, speed)


def measure_reactive_curved(repeats: int) -> dict[str, float]:
  """Timings in ms of `reactive.simulate` on curved lanes (`_curved_cache`), steady state.

  Keys: proposals (100 rollouts at once), rollout (one rollout), first (the first call, which
  compiles).
  """
  from drivefuture_jax.metrics.pdm import reactive

  rng = np.random.default_rng(2)
  caches = [_curved_cache(rng, f"{i:016x}") for i in range(repeats)]
  t = np.arange(41) * 0.1
  heading = rng.uniform(-np.pi, np.pi, 100)
  speed = rng.uniform(0, 8, 100)
  start = rng.uniform(-15, 15, (100, 2))
  states = np.zeros((100, 41, 11))
  states[..., 0] = start[:, :1] + (speed * np.cos(heading))[:, None] * t
  states[..., 1] = start[:, 1:] + (speed * np.sin(heading))[:, None] * t
  states[..., 2] = heading[:, None]
  states[..., 3] = speed[:, None]

  def per_call(rows, rounds=1):
    t0 = time.perf_counter()
    for _ in range(rounds):
      for c in caches:
        reactive.simulate(c, states[rows])
    return (time.perf_counter() - t0) / (rounds * len(caches)) * 1e3

  t0 = time.perf_counter()
  reactive.simulate(caches[0], states)
  reactive.simulate(caches[0], states[:1])
  out = {"first": (time.perf_counter() - t0) * 1e3}
  per_call(slice(None))
  per_call(slice(0, 1))
  out["proposals"] = per_call(slice(None))
  out["rollout"] = per_call(slice(0, 1), rounds=3)
  return out


def _run_worker(source: Path, repeats: int) -> tuple[float, float]:
  """Runs `measure` in a fresh interpreter that imports `drivefuture_jax` from `source`."""
  env = dict(os.environ, PYTHONPATH=str(source))
  out = subprocess.run(
    [sys.executable, str(Path(__file__).resolve()), "--worker", "--repeats", str(repeats)],
    env=env,
    cwd=tempfile.gettempdir(),
    check=True,
    capture_output=True,
    text=True,
  ).stdout.split()
  return float(out[-2]), float(out[-1])


def _export(rev: str, dest: Path) -> None:
  archive = subprocess.run(
    ["git", "-C", str(REPO), "archive", rev, "drivefuture_jax"], check=True, capture_output=True
  ).stdout
  subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def _summary(name: str, runs: list[tuple[float, float]]) -> tuple[float, float]:
  score = [r[0] for r in runs]
  build = [r[1] for r in runs]
  print(
    f"{name}: proposals best {min(score):.1f} median {statistics.median(score):.1f} ms, "
    f"cache best {min(build):.1f} median {statistics.median(build):.1f} ms"
  )
  return min(score), min(build)


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--reference", nargs="?", const=BASELINE_REV, default=None, metavar="REV")
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.worker:
    score_ms, build_ms = measure(args.repeats)
    print(score_ms, build_ms)
    return
  if args.reference is None:
    r = measure_reactive(args.repeats)
    print(f"reactive: {r['proposals']:.1f} ms per 100 proposals, {r['rollout']:.1f} ms per rollout")
    print(
      f"reactive first pass (compiling): {r['first_proposals']:.0f} ms per 100 proposals, "
      f"{r['first_rollout']:.0f} ms per rollout"
    )
    r = measure_reactive_curved(args.repeats)
    print(
      f"reactive curved: {r['proposals']:.1f} ms per 100 proposals, {r['rollout']:.1f} ms per "
      f"rollout (first calls, compiling: {r['first']:.0f} ms)"
    )
    print(RESULT.format(*measure(args.repeats)))
    return
  with tempfile.TemporaryDirectory() as tmp:
    ref_src = Path(tmp)
    _export(args.reference, ref_src)
    current, reference = [], []
    for _ in range(args.rounds):
      current.append(_run_worker(REPO, args.repeats))
      reference.append(_run_worker(ref_src, args.repeats))
  ref_best = _summary(f"reference {args.reference[:12]}", reference)
  cur_best = _summary("working tree", current)
  ratios = [r / c for r, c in zip(ref_best, cur_best, strict=True)]
  med = [
    statistics.median([r[i] for r in reference]) / statistics.median([c[i] for c in current])
    for i in range(2)
  ]
  print(
    f"speed-up (reference / working tree): proposals {ratios[0]:.2f}x best, {med[0]:.2f}x median;"
    f" cache {ratios[1]:.2f}x best, {med[1]:.2f}x median"
  )
  print(RESULT.format(*cur_best))


if __name__ == "__main__":
  main()
