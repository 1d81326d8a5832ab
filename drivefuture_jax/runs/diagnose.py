"""Diagnostics of a trained DriveFuture run's foresight mechanism, so a failure can be explained.

  python -m drivefuture_jax.runs.diagnose --workdir RUN --split SPLIT --out DIR [--max-tokens N]

Five measurements on a split's tokens (their feature cache, built when missing):

(a) `latent_similarity`: per token, cosine similarity and MSE between a future latent and the
    encoded real future. The latents are the world model's Z_hat = f_psi(Z_t; phi(tau)) for the
    human trajectory ("gt"), the kinematic rollout ("kin") and the null intent ("null"). The
    targets are the grounded condition the planner trains on while alpha ~ 1,
    Z_tilde = adapter(Z_hat_gt, Z_{t+T}) ("teacher", with the future alignment adapter), and the
    future BEV tokens pooled onto the K latent cells ("pooled", the MSE row's regression target;
    under implicit supervision the latent need not live in the encoder's space). Only tokens with
    a future frame count. A predicted latent that is no closer to the teacher than the null or
    kinematic one carries no foresight.
(b) `eps_branch_trace`: over the denoising steps of the PFG sampler, the relative difference of
    the branches' noise predictions, ||eps_kin - eps_null|| / ||eps_null|| and
    ||eps_tw - eps_null|| / ||eps_null||, every branch computed at every step (whatever its
    weight), the sample following the guided estimate. Zero means the future latent does not
    reach the planner (its future cross-attention is zero-initialised and may barely grow).
(c) `alpha_curve`: LatentAlign's alpha(e) over the run's training steps
    (`training.steps.epoch_and_alpha`, the run's config and steps per epoch), and where the run's
    checkpoint stands on it.
(d) `guidance_scale_scores`: EPDMS (PDMS for v1 caches) of the selected proposal, the mean and
    the best proposal, with both PFG weights scaled by each factor (0 = guidance off, 1 = the
    run's schedule), same noise for every scale (the notebook's `runs.explore` helpers).
(e) `runs.probe.probe_section`: does the encoder see the agents? Ridge regression from the BEV
    tokens of the present frame (`model.encode`) and of the future frame (`model.encode_future`,
    the teacher's input) to the agents' ground truth of that frame read from the logs (lead gap
    in the ego lane, the adjacent-lane car's x and |y|, the nearest pedestrian's x and |y|,
    presence flags, the light ahead: `metrics.perception_probe`), cross-validated by log, R^2
    with 95 % intervals; printed as `probe:` lines. A split of one log has no cross-validation
    by log.

Outputs in DIR: diagnostics.json (every summary, per scenario family when the world has
labels; the probe under "probe"), diagnostics.md (the summary tables), latent_similarity.png,
eps_branches.png, alpha.png and guidance_scales.png. The functions take a model or explicit
arrays, so a notebook calls them one by one; `diagnose_run` is the whole CLI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.synthetic.scenarios import read_labels
from drivefuture_jax.diffusion.guidance import PFGSchedule, StepWeights, step_weights
from drivefuture_jax.diffusion.sampler import (
  SamplerConfig,
  null_kin_branch,
  scene_context,
  tweedie_branch,
)
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.metrics import perception_probe
from drivefuture_jax.metrics.pdm.aggregate import finite_or_none
from drivefuture_jax.models.adapter import pooled_future_target
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.models.trajectory_tokenizer import kinematic_rollout, trajectory_to_action
from drivefuture_jax.runs import build, explore, probe
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.evaluation import token_keys
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.steps import StepConfig, epoch_and_alpha

Array = jax.Array

LATENTS = ("gt", "kin", "null")
"""The world model's future latents compared with the real future: intent from the human
trajectory, the kinematic rollout, the null intent."""

DEFAULT_SCALES = (0.0, 0.5, 1.0, 2.0)
"""Factors on both PFG weights for (d): guidance off, half, the run's schedule, double."""


class DiagnosticsError(ValueError):
  """A run or split the diagnostics cannot use (the message names it and the fix)."""


# ---------------------------------------------------------------------------------------------
# (a) Predicted future latent vs the encoded real future


def latent_similarity(a: Array, b: Array) -> dict[str, Array]:
  """Per-sample similarity of two latents (the one code path of every comparison in (a)).

  Args:
    a, b: (B, K, D) latents (or any (B, ...) pair of equal shape).

  Returns:
    `cosine` (B,) of the flattened latents, `mse` (B,) mean squared difference, `rel_mse` (B,)
    the MSE over the mean square of `b` (scale-free: 1 is as far as the zero latent).
  """
  if a.shape != b.shape:
    raise ValueError(f"latent_similarity needs equal shapes, got {a.shape} and {b.shape}")
  a = a.reshape(a.shape[0], -1).astype(jnp.float32)
  b = b.reshape(b.shape[0], -1).astype(jnp.float32)
  dot = jnp.sum(a * b, -1)
  norms = jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1)
  mse = jnp.mean((a - b) ** 2, -1)
  return {
    "cosine": dot / jnp.maximum(norms, 1e-12),
    "mse": mse,
    "rel_mse": mse / jnp.maximum(jnp.mean(b**2, -1), 1e-12),
  }


def future_latents(
  model: DriveFuture, images: Array, status: Array, ego_motion: Array, trajectory: Array
) -> dict[str, Array]:
  """The world model's future latents Z_hat for the three intents, (B, K, D) each.

  Args:
    model: a DriveFuture with a world model (`use_wm=True`).
    images: (B, F, V, H, W, 3) uint8; status: (B, 8); ego_motion: (B, 4);
    trajectory: (B, T, 3) the human future (the "gt" intent).

  Returns:
    {"gt", "kin", "null"} -> (B, K, D), and "z_t" the scene latent (B, N, D).
  """
  if not model.use_wm:
    raise DiagnosticsError("the model has no world model (model.use_wm=False): no future latent")
  z_t, _ = model.encode(images, status)
  b = z_t.shape[0]
  kin = kinematic_rollout(ego_motion[:, :2], ego_motion[:, 2:], horizon=model.horizon)
  intents = jnp.stack(
    [model.tokenizer(trajectory), model.tokenizer(kin), model.tokenizer.null((b,))], axis=1
  )  # (B, 3, T, D)
  z = model.world_model.predict(model.world_model.scene_kv(z_t), intents)
  return {"gt": z[:, 0], "kin": z[:, 1], "null": z[:, 2], "z_t": z_t}


def future_targets(model: DriveFuture, z_hat_gt: Array, future_images: Array) -> dict[str, Array]:
  """The encoded real future as the comparisons' targets, (B, K, D) each.

  Args:
    model: the DriveFuture.
    z_hat_gt: the world model's latent for the human trajectory (the adapter's queries).
    future_images: (B, V, H, W, 3) uint8 panoramas at t + t_f.

  Returns:
    "teacher": adapter(Z_hat_gt, Z_{t+T}) when the model has the adapter (`use_interact`);
    "pooled": the future BEV tokens averaged onto the K cells (`pooled_future_target`).
  """
  z_future = model.encode_future(future_images)
  out = {"pooled": pooled_future_target(z_future, model.encoder.bev_grid, z_hat_gt.shape[1])}
  if model.use_interact:
    out["teacher"] = model.adapter(z_hat_gt, z_future)
  return out


def latent_comparison(model: DriveFuture, batch: Mapping[str, Array]) -> dict[str, Array]:
  """(a) for one batch: every latent against every target, and the latents against each other.

  Args:
    model: a DriveFuture with a world model.
    batch: `images`, `status`, `ego_motion`, `trajectory`, `future_images`.

  Returns:
    "<latent>_vs_<target>/<measure>" -> (B,) for latents gt, kin, null and targets teacher,
    pooled; "gt_vs_kin/..." and "gt_vs_null/..." (how much the intent moves the latent).
  """
  z = future_latents(
    model, batch["images"], batch["status"], batch["ego_motion"], batch["trajectory"]
  )
  targets = future_targets(model, z["gt"], batch["future_images"])
  out = {}
  pairs = [(name, target) for target in targets for name in LATENTS]
  pairs += [("gt", "kin"), ("gt", "null")]
  for a, b in pairs:
    other = targets[b] if b in targets else z[b]
    for measure, v in latent_similarity(z[a], other).items():
      out[f"{a}_vs_{b}/{measure}"] = v
  return out


CONDITIONS = ("teacher", "gt", "kin", "null", "none")
"""Planning conditions of `condition_losses`: the grounded teacher (the real future), the world
model's latents for the three intents, and no future latent at all."""


def condition_losses(
  model: DriveFuture,
  batch: Mapping[str, Array],
  key: Array,
  *,
  schedule: DDPMSchedule,
  num_draws: int = 4,
) -> dict[str, Array]:
  """(a, continued): the planner's denoising loss under each planning condition.

  The training objective's ||eps - eps_hat||^2 with the same timesteps and noise for every
  condition: under the teacher adapter(Z_hat_gt, Z_{t+T}) (what the real future is worth to
  this planner, an oracle), Z_hat of the human, kinematic and null intents, and no future
  latent ("none"). A teacher no better than "none" means the encoded future adds nothing the
  planner uses.

  Args:
    model: a DriveFuture whose planner conditions on future latents.
    batch: `images`, `status`, `ego_motion`, `trajectory`, `future_images`.
    key: PRNG key of the timesteps and noise.
    schedule: the DDPM schedule.
    num_draws: (t, eps) draws per scene, averaged.

  Returns:
    condition -> (B,) mean squared noise error ("teacher" only with the adapter).
  """
  if not model.use_wm_to_dit:
    raise DiagnosticsError("the planner ignores future latents: no planning condition to vary")
  z = future_latents(
    model, batch["images"], batch["status"], batch["ego_motion"], batch["trajectory"]
  )
  conditions = {"gt": z["gt"], "kin": z["kin"], "null": z["null"], "none": None}
  targets = future_targets(model, z["gt"], batch["future_images"])
  if "teacher" in targets:
    conditions = {"teacher": targets["teacher"], **conditions}
  a0 = trajectory_to_action(batch["trajectory"], model.traj_mean, model.traj_std)
  b = a0.shape[0]
  out = {name: jnp.zeros((b,), jnp.float32) for name in conditions}
  for k in jax.random.split(key, num_draws):
    k_t, k_eps = jax.random.split(k)
    t = jax.random.randint(k_t, (b,), 0, schedule.num_train_timesteps)
    eps = jax.random.normal(k_eps, a0.shape)
    a_s = schedule.q_sample(a0, t, eps)
    for name, cond in conditions.items():
      eps_hat = model.planner(a_s, t, z["z_t"], cond)
      out[name] = out[name] + jnp.mean((eps - eps_hat) ** 2, axis=(1, 2)) / num_draws
  return out


# ---------------------------------------------------------------------------------------------
# (b) Branch differences over the denoising steps


def _relative_difference(eps: Array, ref: Array) -> Array:
  """||eps - ref|| / ||ref|| over (T, C): (B, P, T, C) -> (B, P)."""
  num = jnp.linalg.norm((eps - ref).reshape(*eps.shape[:2], -1), axis=-1)
  den = jnp.linalg.norm(ref.reshape(*ref.shape[:2], -1), axis=-1)
  return num / jnp.maximum(den, 1e-12)


def eps_branch_trace(
  model: DriveFuture,
  z_t: Array,
  ego_motion: Array,
  keys: Array,
  weights: StepWeights,
  *,
  schedule: DDPMSchedule,
  config: SamplerConfig,
) -> dict[str, Array]:
  """(b): the PFG sampler's steps with every branch evaluated at every step.

  The sample follows the guided estimate eps = eps_null + w_kin (eps_kin - eps_null)
  + w_tw (eps_tw - eps_null) (eq. pfg_combine) with the sampler's own branch functions; unlike
  the sampler, the kinematic and Tweedie branches run also where their weight is 0.

  Args:
    model: a DriveFuture whose planner conditions on future latents (`use_wm_to_dit`).
    z_t: (B, N, D) scene latents; ego_motion: (B, 4); keys: (B,) PRNG keys (one per scene).
    weights: the per-step weights, (S,) each.
    schedule: the DDPM schedule; config: P, S and the stepper.

  Returns:
    (S, B, P) each: "kin" ||eps_kin - eps_null|| / ||eps_null||, "tw" the same for eps_tw,
    "guided" ||eps - eps_null|| / ||eps_null||; "proposals_actions" (B, P, T, C) the final a_0.
  """
  if not model.use_wm_to_dit:
    raise DiagnosticsError(
      "the planner ignores future latents (model.use_wm or use_wm_to_dit is off): no branches"
    )
  s = config.num_steps
  weights = weights.validate(s)
  p, t_len, c = config.num_proposals, model.horizon, 4
  ctx = scene_context(model, z_t, ego_motion)
  timesteps = jnp.asarray(schedule.inference_timesteps(s))

  def noise(i):
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, i), (p, t_len, c)))(keys)

  def step(a, inputs):
    i, t, t_prev, w_kin, w_tw = inputs
    e_s = model.planner.time_embedding(t)
    eps_null, eps_kin = null_kin_branch(model, ctx, a, e_s)
    eps_tw = tweedie_branch(model, ctx, a, e_s, eps_null, t, schedule=schedule)
    eps = eps_null + w_kin * (eps_kin - eps_null) + w_tw * (eps_tw - eps_null)
    a_next = config.stepper(schedule, a, eps, t, t_prev, noise(i))
    ratios = (
      _relative_difference(eps_kin, eps_null),
      _relative_difference(eps_tw, eps_null),
      _relative_difference(eps, eps_null),
    )
    return a_next, ratios

  xs = (jnp.arange(s), timesteps[:-1], timesteps[1:], weights.w_kin, weights.w_tw)
  a_final, (kin, tw, guided) = jax.lax.scan(step, noise(s), xs)
  return {"kin": kin, "tw": tw, "guided": guided, "proposals_actions": a_final}


def future_attention_norms(model: DriveFuture) -> list[dict[str, float]]:
  """Per DiT block, the Frobenius norm of the future cross-attention's (zero-initialised) output
  projection and, for scale, that of the scene cross-attention's output projection."""
  rows = []
  for i, blk in enumerate(model.planner.blocks):
    if not getattr(blk, "use_future", False):
      continue
    rows.append(
      {
        "block": i,
        "future_out_norm": float(jnp.linalg.norm(blk.future_attn.out.kernel[...])),
        "scene_out_norm": float(jnp.linalg.norm(blk.scene_attn.out.kernel[...])),
      }
    )
  return rows


# ---------------------------------------------------------------------------------------------
# (c) LatentAlign alpha over training


def alpha_curve(step_cfg: StepConfig, total_steps: int, num_points: int = 200) -> dict[str, Any]:
  """(c): alpha(e) at `num_points` training steps from 0 to `total_steps`.

  Args:
    step_cfg: the run's `StepConfig` (steps per epoch, E, beta, e0, force_alpha_one).
    total_steps: the run's training steps (epochs x steps per epoch).
    num_points: samples of the curve.

  Returns:
    `steps`, `epochs`, `alpha` lists, and the first steps where alpha falls below 0.5 and 0.05
    (None where it never does).
  """
  steps = np.unique(np.linspace(0, max(total_steps, 1), num_points).round().astype(np.int64))
  epochs, alpha = epoch_and_alpha(step_cfg, jnp.asarray(steps))
  alpha = np.broadcast_to(np.asarray(alpha, np.float64), steps.shape)  # scalar if forced

  def first_below(x):
    hit = np.nonzero(alpha < x)[0]
    return None if hit.size == 0 else int(steps[hit[0]])

  return {
    "steps": steps.tolist(),
    "epochs": np.asarray(epochs, np.float64).tolist(),
    "alpha": alpha.tolist(),
    "step_alpha_below_0.5": first_below(0.5),
    "step_alpha_below_0.05": first_below(0.05),
  }


def alpha_at(step_cfg: StepConfig, step: int) -> float:
  """alpha(e) at one training step."""
  return float(epoch_and_alpha(step_cfg, jnp.asarray(step))[1])


# ---------------------------------------------------------------------------------------------
# (d) Scores by guidance scale


def scaled_schedules(base: PFGSchedule, scales: Sequence[float]) -> dict[str, PFGSchedule]:
  """`{"x<scale>": base with w_kin_max and w_tw_max times scale}` for each scale."""
  out = {}
  for s in scales:
    if s < 0:
      raise DiagnosticsError(f"guidance scales must be >= 0, got {s}")
    out[f"x{s:g}"] = dataclasses.replace(
      base, w_kin_max=base.w_kin_max * s, w_tw_max=base.w_tw_max * s
    )
  return out


def guidance_scale_scores(
  planner: explore.Planner,
  batch: Mapping[str, Any],
  caches: Sequence[Any],
  scales: Sequence[float] = DEFAULT_SCALES,
  *,
  seed: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
  """(d) for one batch: PDM scores of the proposals under each scaled schedule (same noise).

  Args:
    planner: the run as `explore.load_trained_model` loads it.
    batch: `images`, `status`, `ego_motion` of B scenes.
    caches: their B metric caches (`explore.metric_caches`).
    scales: factors on both PFG weights.
    seed: initial-noise seed (`explore.sample_with_schedule`).

  Returns:
    name ("x<scale>") -> "selected" (B,) score of the selected proposal, "mean" (B,) over the
    proposals, "best" (B,) of the best proposal, "spread" (B,) mean endpoint distance (m) of the
    proposals from their mean endpoint.
  """
  out = {}
  for name, schedule in scaled_schedules(planner.schedule, scales).items():
    sampled = explore.sample_with_schedule(planner, batch, schedule=schedule, seed=seed)
    score = explore.score_proposals(caches, sampled.proposals)["score"]
    pick = np.asarray(sampled.selected_index)[:, None]
    ends = np.asarray(sampled.proposals)[:, :, -1, :2]
    out[name] = {
      "selected": np.take_along_axis(score, pick, axis=1)[:, 0],
      "mean": np.nanmean(score, axis=1),
      "best": np.nanmax(score, axis=1),
      "spread": np.linalg.norm(ends - ends.mean(axis=1, keepdims=True), axis=-1).mean(-1),
    }
  return out


# ---------------------------------------------------------------------------------------------
# Summaries


def summarize(values: np.ndarray) -> dict[str, float | int]:
  """mean, q25, median, q75, min, max and count of the finite values (NaN stats when none)."""
  v = np.asarray(values, np.float64).ravel()
  v = v[np.isfinite(v)]
  if v.size == 0:
    return {"mean": math.nan, "q25": math.nan, "median": math.nan, "q75": math.nan, "n": 0}
  q25, q50, q75 = np.percentile(v, [25, 50, 75])
  return {
    "mean": float(v.mean()),
    "q25": float(q25),
    "median": float(q50),
    "q75": float(q75),
    "min": float(v.min()),
    "max": float(v.max()),
    "n": int(v.size),
  }


def by_family(
  tokens: Sequence[str], values: np.ndarray, labels: Mapping[str, str] | None
) -> dict[str, float]:
  """Mean of per-token `values` per scenario family ("unlabelled" for tokens without one)."""
  if not labels:
    return {}
  groups: dict[str, list[float]] = {}
  for t, v in zip(tokens, np.asarray(values, np.float64), strict=True):
    groups.setdefault(labels.get(t, "unlabelled"), []).append(float(v))
  return {f: float(np.nanmean(v)) for f, v in sorted(groups.items())}


def family_counts(tokens: Sequence[str], labels: Mapping[str, str] | None) -> dict[str, int]:
  """Tokens per scenario family (the `by_family` groups)."""
  if not labels:
    return {}
  counts: dict[str, int] = {}
  for t in tokens:
    counts[labels.get(t, "unlabelled")] = counts.get(labels.get(t, "unlabelled"), 0) + 1
  return dict(sorted(counts.items()))


# ---------------------------------------------------------------------------------------------
# The whole run


@dataclasses.dataclass(frozen=True, kw_only=True)
class DiagnoseSettings:
  """What `diagnose_run` measures.

  Attributes:
    max_tokens: tokens of the split used (evenly spaced over it); 0 = all.
    batch_size: scenes per model call.
    scales: guidance-weight factors for (d); empty skips (d) (no metric caches needed).
    seed: noise seed (the evaluation's per-token keys).
    probe: run (e), the perception probe.
  """

  max_tokens: int = 64
  batch_size: int = 8
  scales: tuple[float, ...] = DEFAULT_SCALES
  seed: int = 0
  probe: bool = True

  def __post_init__(self):
    if self.max_tokens < 0 or self.batch_size < 1:
      raise DiagnosticsError(
        f"max_tokens must be >= 0 and batch_size >= 1, got {self.max_tokens}, {self.batch_size}"
      )


def pick_tokens(tokens: Sequence[str], max_tokens: int) -> list[str]:
  """Up to `max_tokens` tokens spread evenly over `tokens` (all when max_tokens is 0)."""
  tokens = list(tokens)
  if max_tokens == 0 or len(tokens) <= max_tokens:
    return tokens
  idx = np.unique(np.linspace(0, len(tokens) - 1, max_tokens).round().astype(int))
  return [tokens[i] for i in idx]


def _batches(cache, tokens: Sequence[str], batch_size: int):
  """(tokens, batch) with the last batch padded by repeating its last scene (same shapes)."""
  for start in range(0, len(tokens), batch_size):
    chunk = list(tokens[start : start + batch_size])
    features = [cache[t] for t in chunk]
    features += [features[-1]] * (batch_size - len(chunk))
    yield chunk, explore.stack_features(features)


def _device_batch(batch: Mapping[str, Any]) -> dict[str, Array]:
  keys = ("images", "status", "ego_motion", "trajectory", "future_images", "has_future")
  return {k: jnp.asarray(batch[k]) for k in keys}


def diagnose_run(
  workdir: str | os.PathLike,
  split: str,
  out: str | os.PathLike,
  settings: DiagnoseSettings | None = None,
  *,
  paths: NavsimPaths | None = None,
  progress: bool = True,
) -> dict[str, Any]:
  """All five diagnostics of a training run on a split; writes DIR's files.

  Args:
    workdir: the training run (its latest checkpoint; EMA parameters when kept).
    split: the split name (its feature cache is built when missing).
    out: output folder.
    settings: `DiagnoseSettings`.
    paths: data roots (default: the environment's OPENSCENE_DATA_ROOT, ...).
    progress: print what is being done.

  Returns:
    The diagnostics (as written to diagnostics.json).

  Raises:
    CheckpointError: `workdir` is no training run; DiagnosticsError: the split has no tokens.
  """
  settings = DiagnoseSettings() if settings is None else settings
  paths = NavsimPaths.from_env() if paths is None else paths
  out = pathlib.Path(out)
  out.mkdir(parents=True, exist_ok=True)
  say = print if progress else (lambda *a, **k: None)
  planner = explore.load_trained_model(workdir)
  config = planner.config
  model = planner.model
  cache = open_feature_cache(config, split, paths=paths, progress=progress)
  tokens = pick_tokens(cache.tokens, settings.max_tokens)
  if not tokens:
    raise DiagnosticsError(f"split {split!r} has no tokens in its feature cache {cache.cache_dir}")
  labels_file = read_labels(paths.openscene_data_root, required=False)
  labels = None if labels_file is None else labels_file.tokens
  say(f"diagnostics of {planner.source} on {split}: {len(tokens)} tokens", flush=True)

  result: dict[str, Any] = {
    "workdir": str(pathlib.Path(workdir).resolve()),
    "step": planner.step,
    "split": split,
    "tokens": len(tokens),
    "model": {
      "use_wm": bool(model.use_wm),
      "use_wm_to_dit": bool(model.use_wm_to_dit),
      "use_interact": bool(model.use_interact),
    },
    "settings": dataclasses.asdict(settings),
    "scenario_families": sorted(set(labels.values())) if labels else [],
  }
  result["alpha"] = _alpha_section(workdir, config, planner.step)
  if model.use_wm_to_dit:
    result["future_attention"] = future_attention_norms(model)

  graphdef = planner.graphdef
  sampler_cfg = dataclasses.replace(build.sampler_config(config), trace=False)
  schedule = planner.diffusion
  weights = step_weights(planner.schedule, sampler_cfg.num_steps)

  @jax.jit
  def compare(params, batch):
    return latent_comparison(nnx.merge(graphdef, params), batch)

  @jax.jit
  def losses(params, batch, key):
    return condition_losses(nnx.merge(graphdef, params), batch, key, schedule=schedule)

  @jax.jit
  def trace(params, batch, keys):
    m = nnx.merge(graphdef, params)
    z_t, _ = m.encode(batch["images"], batch["status"])
    r = eps_branch_trace(
      m, z_t, batch["ego_motion"], keys, weights, schedule=schedule, config=sampler_cfg
    )
    return {k: r[k].mean(-1) for k in ("kin", "tw", "guided")}  # (S, B): mean over proposals

  latent_rows: dict[str, list] = {}
  eps_rows: dict[str, list] = {}
  loss_rows: dict[str, list] = {}
  has_future: list = []
  for chunk, batch in _batches(cache, tokens, settings.batch_size):
    n = len(chunk)
    dev = _device_batch(batch)
    has_future.append(np.asarray(batch["has_future"])[:n].astype(bool))
    if model.use_wm:
      for k, v in compare(planner.params, dev).items():
        latent_rows.setdefault(k, []).append(np.asarray(v)[:n])
    if model.use_wm_to_dit:
      padded = list(chunk) + [chunk[-1]] * (settings.batch_size - n)
      keys = token_keys(np.asarray(padded), settings.seed)
      for k, v in trace(planner.params, dev, keys).items():
        eps_rows.setdefault(k, []).append(np.asarray(v)[:, :n])
      key = jax.random.fold_in(jax.random.key(settings.seed), len(has_future))
      for k, v in losses(planner.params, dev, key).items():
        loss_rows.setdefault(k, []).append(np.asarray(v)[:n])
  has_future = np.concatenate(has_future)
  result["tokens_with_future"] = int(has_future.sum())
  fut_tokens = [t for t, h in zip(tokens, has_future, strict=True) if h]
  result["family_tokens"] = family_counts(tokens, labels)
  result["token_list"] = list(tokens)

  if latent_rows:
    say("(a) future latents vs the encoded real future", flush=True)
    per_token = {k: np.concatenate(v)[has_future] for k, v in latent_rows.items()}
    result["latents"] = {
      k: {**summarize(v), "by_family": by_family(fut_tokens, v, labels)}
      for k, v in per_token.items()
    }
  else:
    result["latents"] = None
  result["condition_losses"] = None
  if loss_rows:
    per_token = {k: np.concatenate(v)[has_future] for k, v in loss_rows.items()}
    result["condition_losses"] = {
      k: {**summarize(v), "by_family": by_family(fut_tokens, v, labels)}
      for k, v in per_token.items()
    }
  if eps_rows:
    say("(b) branch differences over the denoising steps", flush=True)
    per_step = {k: np.concatenate(v, axis=1) for k, v in eps_rows.items()}  # (S, N)
    result["eps"] = {
      "w_kin": np.asarray(weights.w_kin).tolist(),
      "w_tw": np.asarray(weights.w_tw).tolist(),
      **{
        k: {
          "per_step": v.mean(1).tolist(),
          "mean": float(v.mean()),
          "max_step": float(v.mean(1).max()),
          "by_family": by_family(tokens, v.mean(0), labels),
        }
        for k, v in per_step.items()
      },
    }
  else:
    result["eps"] = None

  result["guidance_scales"] = None
  if settings.scales and model.use_wm_to_dit:
    say(f"(d) scores by guidance scale {list(settings.scales)}", flush=True)
    result["guidance_scales"] = _scale_section(planner, cache, tokens, split, settings, labels)
  elif settings.scales:
    result["guidance_scales_note"] = "the planner ignores future latents: PFG has no effect"

  result["probe"] = None
  if settings.probe:
    say("(e) perception probe: BEV tokens -> the agents' ground truth, by log", flush=True)
    result["probe"] = probe.probe_section(
      planner, cache, tokens, split, batch_size=settings.batch_size, seed=settings.seed, paths=paths
    )
    frames = {k: result["probe"][k] for k in ("present", "future")}
    for line in perception_probe.probe_lines(frames):
      print(line, flush=True)

  (out / "diagnostics.json").write_text(json.dumps(_finite(result), indent=2) + "\n")
  (out / "diagnostics.md").write_text(markdown_summary(result))
  write_plots(result, out)
  say(f"wrote {out / 'diagnostics.json'} and {out / 'diagnostics.md'}", flush=True)
  return result


def _alpha_section(workdir, config, step: int | None) -> dict[str, Any]:
  """(c) from the run's config and batch.json (its steps per epoch)."""
  batch_json = pathlib.Path(workdir) / "batch.json"
  if not batch_json.is_file():
    raise DiagnosticsError(
      f"{batch_json} not found: {workdir} was not written by train.py (it records the steps "
      "per epoch that LatentAlign's alpha depends on)"
    )
  steps_per_epoch = int(json.loads(batch_json.read_text())["steps_per_epoch"])
  step_cfg = build.train_settings(config).step_config(steps_per_epoch)
  total = int(float(config.train.epochs) * steps_per_epoch)
  curve = alpha_curve(step_cfg, total)
  return {
    **curve,
    "steps_per_epoch": steps_per_epoch,
    "total_steps": total,
    "checkpoint_step": step,
    "alpha_at_checkpoint": None if step is None else alpha_at(step_cfg, step),
    "force_alpha_one": bool(step_cfg.force_alpha_one),
  }


def _scale_section(planner, cache, tokens, split, settings, labels) -> dict[str, Any]:
  """(d) over the tokens: per scale, the means and per-family means of the selected score."""
  split_obj, loader = explore.open_split(split)
  per: dict[str, dict[str, list]] = {}
  for chunk, batch in _batches(cache, tokens, settings.batch_size):
    n = len(chunk)
    caches = explore.metric_caches(loader, chunk)
    caches += [caches[-1]] * (settings.batch_size - n)
    for name, cols in guidance_scale_scores(
      planner, batch, caches, settings.scales, seed=settings.seed
    ).items():
      for col, v in cols.items():
        per.setdefault(name, {}).setdefault(col, []).append(np.asarray(v)[:n])
  out = {}
  for name, cols in per.items():
    cols = {c: np.concatenate(v) for c, v in cols.items()}
    out[name] = {
      **{c: float(np.nanmean(v)) for c, v in cols.items()},
      "selected_by_family": by_family(tokens, cols["selected"], labels),
    }
  return out


def _finite(x):
  """JSON-safe: NaN/inf floats become None."""
  if isinstance(x, float):
    return finite_or_none(x)
  if isinstance(x, dict):
    return {k: _finite(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_finite(v) for v in x]
  return x


# ---------------------------------------------------------------------------------------------
# Markdown and plots


def _f(x, digits: int = 3) -> str:
  return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _fam(result: Mapping[str, Any], family: str) -> str:
  """A family's name with its token count, "cut_in (12)"."""
  n = result.get("family_tokens", {}).get(family)
  return family if n is None else f"{family} ({n})"


def markdown_summary(result: Mapping[str, Any]) -> str:
  """The diagnostics as markdown tables (what diagnostics.md holds)."""
  lines = [
    f"# Diagnostics of {result['workdir']} (step {result['step']}) on {result['split']}",
    "",
    f"{result['tokens']} tokens ({result.get('tokens_with_future', '-')} with a future frame). "
    f"Model: {result['model']}.",
    "",
  ]
  lat = result.get("latents")
  lines += ["## (a) Future latent vs the encoded real future", ""]
  if lat:
    lines += [
      "Latents Z_hat = f_psi(Z_t; intent) for the human trajectory (gt), the kinematic rollout "
      "(kin) and the null intent; targets: teacher = adapter(Z_hat_gt, Z_future) (the grounded "
      "condition), pooled = future BEV tokens on the K cells. rel_mse = MSE / mean square of "
      "the target.",
      "",
      "| comparison | cosine mean | cosine q25 / median / q75 | rel_mse mean | mse mean |",
      "|---|---|---|---|---|",
    ]
    names = sorted({k.split("/")[0] for k in lat})
    for name in names:
      c, r, m = lat[f"{name}/cosine"], lat[f"{name}/rel_mse"], lat[f"{name}/mse"]
      lines.append(
        f"| {name} | {_f(c['mean'])} | {_f(c['q25'])} / {_f(c['median'])} / {_f(c['q75'])} "
        f"| {_f(r['mean'])} | {_f(m['mean'], 4)} |"
      )
    fams = lat.get("gt_vs_teacher/cosine", {}).get("by_family")
    if fams:
      lines += ["", "Cosine to the teacher by scenario family:", ""]
      lines += ["| family | gt | kin | null |", "|---|---|---|---|"]
      for fam in fams:
        vals = [lat[f"{n}_vs_teacher/cosine"]["by_family"].get(fam) for n in LATENTS]
        lines.append(f"| {_fam(result, fam)} | " + " | ".join(_f(v) for v in vals) + " |")
  else:
    lines.append("Not applicable: the run has no world model.")
  cl = result.get("condition_losses")
  if cl:
    lines += [
      "",
      "Denoising loss ||eps - eps_hat||^2 of the planner under each condition (same timesteps "
      "and noise; teacher = the real future through the adapter, an oracle; none = no future "
      "latent):",
      "",
      "| condition | mean | q25 / median / q75 |",
      "|---|---|---|",
    ]
    for name, v in cl.items():
      lines.append(
        f"| {name} | {_f(v['mean'], 4)} | {_f(v['q25'], 4)} / {_f(v['median'], 4)} / "
        f"{_f(v['q75'], 4)} |"
      )
  lines += ["", "## (b) Branch differences over the denoising steps", ""]
  eps = result.get("eps")
  if eps:
    s = len(eps["w_kin"])
    marks = sorted({0, s // 4, s // 2, (3 * s) // 4, s - 1})
    lines += [
      "||eps_b - eps_null|| / ||eps_null||, mean over tokens and proposals (step 0 the "
      "noisiest); `guided` is the mixture the sampler applies.",
      "",
      "| step | w_kin | w_tw | kin | tw | guided |",
      "|---|---|---|---|---|---|",
    ]
    for i in marks:
      lines.append(
        f"| {i} | {_f(eps['w_kin'][i], 2)} | {_f(eps['w_tw'][i], 2)} | "
        f"{_f(eps['kin']['per_step'][i], 4)} | {_f(eps['tw']['per_step'][i], 4)} | "
        f"{_f(eps['guided']['per_step'][i], 4)} |"
      )
    lines.append(
      f"| mean | | | {_f(eps['kin']['mean'], 4)} | {_f(eps['tw']['mean'], 4)} | "
      f"{_f(eps['guided']['mean'], 4)} |"
    )
    if eps["tw"].get("by_family"):
      lines += ["", "| family | kin | tw | guided |", "|---|---|---|---|"]
      for fam in eps["tw"]["by_family"]:
        vals = [eps[k]["by_family"][fam] for k in ("kin", "tw", "guided")]
        lines.append(f"| {_fam(result, fam)} | " + " | ".join(_f(v, 4) for v in vals) + " |")
  else:
    lines.append("Not applicable: the planner ignores future latents.")
  fa = result.get("future_attention")
  if fa:
    lines += ["", "Future cross-attention output projection (zero at initialisation):", ""]
    lines += ["| block | ||W_out future|| | ||W_out scene|| |", "|---|---|---|"]
    lines += [
      f"| {r['block']} | {_f(r['future_out_norm'])} | {_f(r['scene_out_norm'])} |" for r in fa
    ]
  a = result["alpha"]
  lines += [
    "",
    "## (c) LatentAlign alpha over training",
    "",
    f"{a['total_steps']} steps ({a['steps_per_epoch']} per epoch); alpha < 0.5 from step "
    f"{a['step_alpha_below_0.5']}, < 0.05 from step {a['step_alpha_below_0.05']}; at the "
    f"checkpoint (step {a['checkpoint_step']}) alpha = {_f(a['alpha_at_checkpoint'])}"
    + (" (force_alpha_one)" if a["force_alpha_one"] else "")
    + ".",
  ]
  lines += ["", "## (d) Scores by guidance scale", ""]
  gs = result.get("guidance_scales")
  if gs:
    lines += [
      "Both PFG weights times the scale (x0 = guidance off, x1 = the run's schedule); same "
      "noise for every scale. Per-token means.",
      "",
      "| scale | selected | mean | best | spread (m) |",
      "|---|---|---|---|---|",
    ]
    for name, row in gs.items():
      lines.append(
        f"| {name} | {_f(row['selected'])} | {_f(row['mean'])} | {_f(row['best'])} | "
        f"{_f(row['spread'], 2)} |"
      )
    fams = next(iter(gs.values()))["selected_by_family"]
    if fams:
      lines += ["", "Selected score by scenario family:", ""]
      lines += ["| family | " + " | ".join(gs) + " |", "|---" * (len(gs) + 1) + "|"]
      for fam in fams:
        lines.append(
          f"| {_fam(result, fam)} | "
          + " | ".join(_f(gs[n]["selected_by_family"].get(fam)) for n in gs)
          + " |"
        )
  else:
    lines.append(result.get("guidance_scales_note", "Skipped."))
  lines += ["", "## (e) Perception probe", ""]
  lines += probe.markdown_lines(result.get("probe"))
  return "\n".join(lines) + "\n"


def write_plots(result: Mapping[str, Any], out: str | os.PathLike) -> list[pathlib.Path]:
  """latent_similarity.png, eps_branches.png, alpha.png, guidance_scales.png (those that apply)."""
  from matplotlib.figure import Figure  # matplotlib is heavy: only when plotting

  out = pathlib.Path(out)
  written = []

  def save(fig, name):
    path = out / name
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    written.append(path)

  lat = result.get("latents")
  if lat:
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    names = sorted({k.split("/")[0] for k in lat})
    cos = [lat[f"{n}/cosine"] for n in names]
    ax.bar(range(len(names)), [c["median"] for c in cos], color="tab:blue")
    # whiskers q25..q75 around the median (never negative, unlike around a skewed mean)
    lo = [max(c["median"] - c["q25"], 0.0) for c in cos]
    hi = [max(c["q75"] - c["median"], 0.0) for c in cos]
    ax.errorbar(range(len(names)), [c["median"] for c in cos], [lo, hi], fmt="none", color="k")
    ax.plot(range(len(names)), [c["mean"] for c in cos], "k^", ms=4, label="mean")
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.legend(fontsize=8)
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("cosine (median, q25-q75)")
    ax.set_title("(a) future latents vs the encoded future")
    save(fig, "latent_similarity.png")
  eps = result.get("eps")
  if eps:
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    for k in ("kin", "tw", "guided"):
      ax.plot(eps[k]["per_step"], label=k)
    ax.set_xlabel("denoising step (0 = noisiest)")
    ax.set_ylabel("||eps_b - eps_null|| / ||eps_null||")
    ax2 = ax.twinx()
    ax2.plot(eps["w_kin"], "k:", lw=1, label="w_kin")
    ax2.plot(eps["w_tw"], "k--", lw=1, label="w_tw")
    ax2.set_ylabel("weight")
    ax.legend(loc="upper left", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)
    ax.set_title("(b) branch differences")
    save(fig, "eps_branches.png")
  a = result["alpha"]
  fig = Figure(figsize=(6, 3))
  ax = fig.subplots()
  ax.plot(a["steps"], a["alpha"])
  if a["checkpoint_step"] is not None:
    ax.axvline(a["checkpoint_step"], color="k", ls=":", label="checkpoint")
    ax.legend(fontsize=8)
  ax.set_xlabel("training step")
  ax.set_ylabel("alpha")
  ax.set_title("(c) LatentAlign alpha")
  save(fig, "alpha.png")
  gs = result.get("guidance_scales")
  if gs:
    fig = Figure(figsize=(6, 3))
    ax = fig.subplots()
    scales = [float(n[1:]) for n in gs]
    for col in ("selected", "mean", "best"):
      ax.plot(scales, [gs[n][col] for n in gs], "o-", label=col)
    ax.set_xlabel("guidance scale (x the run's weights)")
    ax.set_ylabel("score")
    ax.legend(fontsize=8)
    ax.set_title("(d) scores by guidance scale")
    save(fig, "guidance_scales.png")
  return written


# ---------------------------------------------------------------------------------------------
# CLI


def _scales(text: str) -> tuple[float, ...]:
  if not text.strip():
    return ()
  try:
    return tuple(float(x) for x in text.split(","))
  except ValueError:
    raise argparse.ArgumentTypeError(
      f"--scales takes numbers like 0,0.5,1,2, got {text!r}"
    ) from None


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m drivefuture_jax.runs.diagnose",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--workdir", required=True, help="training run (train.py's workdir)")
  parser.add_argument("--split", required=True, help="split name, e.g. synthetic_test")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--max-tokens", type=int, default=64, help="tokens used (0 = all)")
  parser.add_argument("--batch-size", type=int, default=8)
  parser.add_argument(
    "--scales",
    type=_scales,
    default=DEFAULT_SCALES,
    help="guidance-weight factors for (d), e.g. 0,0.5,1,2; empty skips (d)",
  )
  parser.add_argument("--seed", type=int, default=0, help="noise seed")
  parser.add_argument("--no-probe", action="store_true", help="skip (e), the perception probe")
  parser.add_argument("--no-progress", action="store_true")
  args = parser.parse_args(argv)
  cache_dir = os.environ.get("DRIVEFUTURE_JAX_CACHE")
  if cache_dir:
    jax.config.update("jax_compilation_cache_dir", cache_dir)
  settings = DiagnoseSettings(
    max_tokens=args.max_tokens,
    batch_size=args.batch_size,
    scales=args.scales,
    seed=args.seed,
    probe=not args.no_probe,
  )
  try:
    diagnose_run(args.workdir, args.split, args.out, settings, progress=not args.no_progress)
  except (DiagnosticsError, CheckpointError, NavsimDataError, perception_probe.ProbeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
