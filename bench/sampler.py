"""Benchmark of the PFG sampler per scene (world model + DiT, backbone excluded and timed apart).

  python bench/sampler.py --config configs/navtrain.py [--scenes 1] [--dtypes float32,bfloat16]
      [--skip-single-branch] [--skip-backbone] [overrides a.b=value ...]

FLOPs come from XLA's cost analysis of the sampler's own pieces, each compiled on its own
(`count_flops`): the step-invariant work (`scene_context`: scene keys/values, Z_null, Z_kin, once
per scene), the timestep embedding and the branches a step runs (`null_kin_branch`,
`null_branch`, `tweedie_branch`, or `single_branch` without PFG). XLA counts a `lax.scan` body
once, so the per-step FLOPs are multiplied by how many steps of each kind the weights give. The
matmul peak of this machine is measured in the same run and dtype, at the start and after each
timed run, and the best is used (on a shared machine the load changes within a run). Each branch
is also timed on its own (ms per call and % of peak): where the time of a step goes. Last line
(float32):
  sampler: <ms> ms/scene, <GFLOP> GFLOP/scene, <pct>% of matmul peak

Without a world model (`model.use_wm=False`) or with `sampler.use_dspcfg=False` every step runs
the single branch, and the PFG line counts it so.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from drivefuture_jax.diffusion import sampler as pfg  # noqa: E402
from drivefuture_jax.diffusion.guidance import StepWeights, step_weights  # noqa: E402
from drivefuture_jax.diffusion.schedules import DDPMSchedule  # noqa: E402
from drivefuture_jax.runs import build  # noqa: E402
from drivefuture_jax.runs.configs import load_config  # noqa: E402


def compiled(fn, *args):
  """`jax.jit(fn)` compiled for `args`: callable, with `cost_analysis()`."""
  return jax.jit(fn).lower(*args).compile()


def flops_of(fn, *args) -> float:
  return _flops(compiled(fn, *args))


def _flops(executable) -> float:
  cost = executable.cost_analysis()
  if isinstance(cost, list):
    cost = cost[0]
  return float(cost.get("flops", 0.0))


def timed(fn, *args, repeats: int = 3) -> float:
  """Best wall time of `repeats` calls after one warm-up, seconds."""
  jax.block_until_ready(fn(*args))
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return best


def matmul_peak(dtype, n: int = 2048) -> float:
  """FLOP/s of an n x n x n matmul in `dtype` with float32 accumulation."""
  a = jnp.ones((n, n), dtype)
  f = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=jnp.float32))
  return 2 * n**3 / timed(f, a, a, repeats=5)


def step_kinds(weights: StepWeights, branches: pfg.Branches) -> dict[str, int]:
  """How many steps run which branches under `weights` (as `guided_noise` picks them)."""
  w = pfg.applied_weights(weights, branches)
  s = weights.num_steps
  if not branches.pfg:
    return {"single": s}
  kin, tw = np.asarray(w.w_kin) > 0, np.asarray(w.w_tw) > 0
  return {
    "null+kin": int(np.sum(kin & ~tw)),
    "null+kin+tweedie": int(np.sum(kin & tw)),
    "null+tweedie": int(np.sum(~kin & tw)),
    "null": int(np.sum(~kin & ~tw)),
  }


def branch_fns(graphdef, schedule: DDPMSchedule, branches: pfg.Branches) -> dict:
  """The branches a step of this config runs, as `fn(params, ctx, a_s, e_s, t) -> eps`."""
  pieces = {
    "single": lambda m, ctx, a, e, t: pfg.single_branch(m, ctx, a, e, kinematic=branches.kinematic),
    "null": lambda m, ctx, a, e, t: pfg.null_branch(m, ctx, a, e),
    "null+kin": lambda m, ctx, a, e, t: pfg.null_kin_branch(m, ctx, a, e),
    # eps_null's values do not change the work: a_s stands in for it
    "tweedie": lambda m, ctx, a, e, t: pfg.tweedie_branch(m, ctx, a, e, a, t, schedule=schedule),
  }
  if not branches.pfg:
    names = ["single"]
  else:
    names = ["null", "tweedie"] + (["null+kin"] if branches.kinematic else [])

  def bind(piece):
    return lambda params, *args: piece(nnx.merge(graphdef, params), *args)

  return {name: bind(pieces[name]) for name in names}


def count_flops(
  graphdef,
  params,
  z_t,
  motion,
  sconf: pfg.SamplerConfig,
  *,
  schedule: DDPMSchedule,
  weights: StepWeights | None = None,
  time_branches: bool = False,
) -> dict:
  """FLOPs of a sampler run on B scenes, from the sampler's own pieces.

  Args:
    graphdef, params: `nnx.split(model)`.
    z_t: scene latents (B, N, D); motion: ego motion (B, 4).
    sconf: the sampler settings.
    schedule: the DDPM schedule.
    weights: the per-step weights (default: `sconf.guidance` at `sconf.num_steps`).
    time_branches: also time each piece (best of 3 calls, seconds, under "seconds").

  Returns:
    dict: total, invariant (once per run), embedding (per step), per_step (FLOPs of each
    branch per call), kinds (steps per kind, `step_kinds`), seconds (per piece, when timed).
  """
  model = nnx.merge(graphdef, params)
  branches = pfg.branches_of(model, sconf)
  weights = step_weights(sconf.guidance, sconf.num_steps) if weights is None else weights
  a_s = jnp.zeros((z_t.shape[0], sconf.num_proposals, model.horizon, 4))
  t = jnp.int32(schedule.num_train_timesteps // 2)

  def context(params, z_t, motion):
    return pfg.scene_context(nnx.merge(graphdef, params), z_t, motion)

  def embedding(params, t):
    return nnx.merge(graphdef, params).planner.time_embedding(t)

  context_fn = compiled(context, params, z_t, motion)
  embedding_fn = compiled(embedding, params, t)
  ctx, e_s = context_fn(params, z_t, motion), embedding_fn(params, t)
  fns = {
    name: compiled(fn, params, ctx, a_s, e_s, t)
    for name, fn in branch_fns(graphdef, schedule, branches).items()
  }
  per_step = {name: _flops(fn) for name, fn in fns.items()}
  invariant, emb = _flops(context_fn), _flops(embedding_fn)
  kinds = step_kinds(weights, branches)
  if branches.pfg:
    nk, null, tw = per_step.get("null+kin", 0.0), per_step["null"], per_step["tweedie"]
    steps = (
      kinds["null+kin"] * nk
      + kinds["null+kin+tweedie"] * (nk + tw)
      + kinds["null+tweedie"] * (null + tw)
      + kinds["null"] * null
    )
  else:
    steps = kinds["single"] * per_step["single"]
  out = dict(
    total=invariant + weights.num_steps * emb + steps,
    invariant=invariant,
    embedding=emb,
    per_step=per_step,
    kinds=kinds,
  )
  if time_branches:
    out["seconds"] = {name: timed(fn, params, ctx, a_s, e_s, t) for name, fn in fns.items()}
  return out


def run(config_path: str, overrides, scenes: int, dtype: str, single_branch: bool = False):
  ov = [f"model.dtype='{dtype}'", *overrides]
  if single_branch:
    ov += ["model.use_wm=False", "sampler.use_dspcfg=False"]
  config = load_config(config_path, ov)
  model = build.build_model(config)
  graphdef, params = nnx.split(model)
  sconf = build.sampler_config(config)
  schedule = DDPMSchedule(num_train_timesteps=config.diffusion.num_train_timesteps)
  m = config.model
  n_tokens = m.bev_grid[0] * m.bev_grid[1] + 1
  z_t = jax.random.normal(jax.random.key(0), (scenes, n_tokens, m.d_model))
  motion = jnp.tile(jnp.array([[8.0, 0.0, 0.3, 0.0]]), (scenes, 1))
  keys = jax.random.split(jax.random.key(1), scenes)
  weights = step_weights(sconf.guidance, sconf.num_steps)

  def sample_fn(p, z, mo, k, w):
    model = nnx.merge(graphdef, p)
    return pfg.pfg_sample(model, z, mo, k, w, schedule=schedule, config=sconf).proposals

  sample = jax.jit(sample_fn)
  t0 = time.perf_counter()
  jax.block_until_ready(sample(params, z_t, motion, keys, weights))
  compile_s = time.perf_counter() - t0
  seconds = timed(sample, params, z_t, motion, keys, weights, repeats=2)
  flops = count_flops(
    graphdef, params, z_t, motion, sconf, schedule=schedule, weights=weights, time_branches=True
  )
  return dict(
    seconds=seconds,
    compile_s=compile_s,
    flops=flops["total"],
    counts=flops,
    proposals=sconf.num_proposals,
    steps=sconf.num_steps,
    scenes=scenes,
  )


def _print_pieces(res, peak: float) -> None:
  c = res["counts"]
  pieces = ", ".join(
    f"{name} {f / 1e9:.3f} GFLOP in {1e3 * c['seconds'][name]:.1f} ms "
    f"({100 * f / c['seconds'][name] / peak:.0f}%)"
    for name, f in c["per_step"].items()
  )
  print(f"  per call (all scenes): {pieces}")


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--config", default="configs/navtrain.py")
  ap.add_argument("--scenes", type=int, default=1)
  ap.add_argument("--dtypes", default="float32,bfloat16")
  ap.add_argument("--skip-backbone", action="store_true")
  ap.add_argument("--skip-single-branch", action="store_true")
  ap.add_argument("overrides", nargs="*", help="config overrides a.b=value")
  args = ap.parse_args()
  print(f"devices: {jax.devices()}")
  dtypes = args.dtypes.split(",")
  peaks = {d: matmul_peak(getattr(jnp, d)) for d in {*dtypes, "float32"}}

  def remeasure(d):
    # a shared machine's load changes within a run: the best peak seen is the machine's
    peaks[d] = max(peaks[d], matmul_peak(getattr(jnp, d)))

  results = {}
  for d in dtypes:
    results[d] = run(args.config, args.overrides, args.scenes, d)
    remeasure(d)
  single = None
  if not args.skip_single_branch:
    single = run(args.config, args.overrides, args.scenes, "float32", single_branch=True)
    remeasure("float32")
  encoder = None
  if not args.skip_backbone:
    config = load_config(args.config, args.overrides)
    graphdef, params = nnx.split(build.build_model(config))
    m = config.model
    images = jnp.zeros((1, m.num_frames, m.num_views, *m.image_size, 3), jnp.uint8)
    status = jnp.zeros((1, 8))
    enc = lambda p, i, s: nnx.merge(graphdef, p).encode(i, s)[0]
    encoder = (m, timed(jax.jit(enc), params, images, status, repeats=1))
    encoder += (flops_of(enc, params, images, status),)
    remeasure("float32")

  for d, p in peaks.items():
    print(f"matmul peak {d} (f32 accumulation, best over the run): {p / 1e9:.1f} GFLOP/s")
  for d, res in results.items():
    ms = 1e3 * res["seconds"] / res["scenes"]
    gflop = res["flops"] / 1e9 / res["scenes"]
    pct = 100 * res["flops"] / res["seconds"] / peaks[d]
    _print_pieces(res, peaks[d])
    print(
      f"PFG {d}: {ms:.1f} ms/scene ({res['proposals']} proposals, {res['steps']} steps, "
      f"steps by kind {res['counts']['kinds']}), {gflop:.2f} GFLOP/scene, {pct:.1f}% of {d} "
      f"peak, step-invariant work {res['counts']['invariant'] / 1e9 / res['scenes']:.4f} "
      f"GFLOP/scene (once per scene), compile {res['compile_s']:.1f} s"
    )
  if single is not None:
    ms = 1e3 * single["seconds"] / single["scenes"]
    pct = 100 * single["flops"] / single["seconds"] / peaks["float32"]
    _print_pieces(single, peaks["float32"])
    print(
      f"single-branch DDPM (use_wm=False, use_dspcfg=False) float32: {ms:.1f} ms/scene, "
      f"{single['flops'] / 1e9 / single['scenes']:.2f} GFLOP/scene, {pct:.1f}% of peak"
    )
  if encoder is not None:
    m, secs, gf = encoder
    print(
      f"encoder ({m.backbone}, {m.num_frames} frames x {m.num_views} views at {m.image_size}): "
      f"{1e3 * secs:.0f} ms/scene, {gf / 1e9:.1f} GFLOP/scene, "
      f"{100 * gf / secs / peaks['float32']:.1f}% of float32 peak"
    )
  f32 = results.get("float32")
  if f32:
    ms = 1e3 * f32["seconds"] / f32["scenes"]
    gflop = f32["flops"] / 1e9 / f32["scenes"]
    pct = 100 * f32["flops"] / f32["seconds"] / peaks["float32"]
    print(f"sampler: {ms:.1f} ms/scene, {gflop:.2f} GFLOP/scene, {pct:.1f}% of matmul peak")


if __name__ == "__main__":
  main()
