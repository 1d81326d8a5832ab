"""Progressive Foresight Guidance sampler (paper Sec. 3.5, App. B.7, Alg. 2).

One `lax.scan` over the denoising steps; P proposals are a batch axis over a batch of B scenes.
Work that does not change across steps runs once per scene, before the scan (`scene_context`):
the planner's keys/values of Z_t, the null and kinematic future latents Z_null and Z_kin and
their keys/values, and the world model's keys/values of Z_t. Per step (`guided_noise`):

  eps_null            under Z_null (shared by all proposals of a scene),
  eps_kin             under Z_kin, only on steps with w_kin(r) > 0 (batched with eps_null),
  eps_tw              under Z_tw = f_psi(Z_t; phi_tau(cumsum(a0_hat))), a0_hat Tweedie's
                      estimate from eps_null, one latent per proposal, only where w_tw(r) > 0,
  eps = eps_null + w_kin (eps_kin - eps_null) + w_tw (eps_tw - eps_null)   (eq. pfg_combine)

followed by the reverse step of a `Stepper` (DDPM or DDIM). Skipped branches cost nothing:
`lax.cond` picks the branch. Without PFG a step makes one prediction (`single_branch`).

The pieces are public so that a benchmark or a notebook calls the sampler's own code:
`scene_context`, the branches `null_branch`, `null_kin_branch`, `tweedie_branch`,
`single_branch`, their mixture `pfg_combine`, and `branches_of` (which of them a model and a
config use). The per-step weights are a `StepWeights` argument
(`drivefuture_jax.diffusion.guidance.step_weights`), so changing a schedule never recompiles.

Shapes by name: B scenes, P proposals, T horizon, C = 4 action channels, S steps, N scene
tokens, K future-latent tokens, D width, H heads, Dh head width.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Protocol

import jax
import jax.numpy as jnp
from flax import nnx, struct

from drivefuture_jax import paper
from drivefuture_jax.diffusion.guidance import PFGSchedule, StepWeights, step_weights
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.models.trajectory_tokenizer import action_to_trajectory, kinematic_rollout

Array = jax.Array
KV = tuple[Array, Array]


# ---------------------------------------------------------------------------------------------
# Reverse steps


class Stepper(Protocol):
  """One reverse step from timestep t to t_prev < t under a noise schedule."""

  def __call__(
    self, schedule: DDPMSchedule, a_s: Array, eps: Array, t: Array, t_prev: Array, noise: Array
  ) -> Array:
    """a_s, eps, noise: (B, P, T, C); t, t_prev: scalar timesteps (t_prev = -1: the end).

    Returns the next sample, (B, P, T, C)."""
    ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class DDPMStep:
  """Ancestral DDPM step (`DDPMSchedule.ddpm_step`): draws fresh noise at every step."""

  def __call__(self, schedule, a_s, eps, t, t_prev, noise):
    return schedule.ddpm_step(a_s, eps, t, t_prev, noise)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DDIMStep:
  """DDIM step (`DDPMSchedule.ddim_step`); eta = 0 is deterministic, eta = 1 DDPM-like."""

  eta: float = 0.0

  def __post_init__(self):
    if not 0.0 <= self.eta <= 1.0:
      raise ValueError(f"DDIMStep eta must be in [0, 1], got {self.eta}")

  def __call__(self, schedule, a_s, eps, t, t_prev, noise):
    return schedule.ddim_step(a_s, eps, t, t_prev, noise, eta=self.eta)


STEPPERS = {"ddpm": DDPMStep, "ddim": DDIMStep}
"""Steppers by the config's `sampler.method` name."""


def stepper_from_name(name: str) -> Stepper:
  """The stepper of a `sampler.method` name ('ddpm' or 'ddim', DDIM with eta = 0)."""
  if name not in STEPPERS:
    raise ValueError(f"sampler method must be one of {sorted(STEPPERS)}, got {name!r}")
  return STEPPERS[name]()


# ---------------------------------------------------------------------------------------------
# Settings and outputs


SELECTIONS = ("medoid", "mean")
"""How the sampler picks one trajectory from its proposals (a learned scorer is evaluation's)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SamplerConfig:
  """Static settings of the sampler (a change recompiles; the weights are an argument).

  Attributes:
    num_proposals: P, proposals per scene.
    num_steps: S, reverse steps (all training timesteps for DDPM by default).
    stepper: the reverse step, `DDPMStep()` (ancestral) or `DDIMStep()` (deterministic).
    use_dspcfg: PFG on; off gives one conditional branch (Z_kin when the kinematic source is on,
      else Z_null) or, without a world model, plain DDPM.
    use_kinematic_extrap: the kinematic guidance source.
    guidance: the weight schedule `make_sample_fn` and `pfg_sample` tabulate when no
      `StepWeights` are passed.
    selection: 'medoid' (design choice 7: the proposal closest to the proposals' mean) or
      'mean' (the mean of the proposals' poses, headings averaged on the circle; not itself a
      proposal). One of `SELECTIONS`.
    trace: also return a `SamplerTrace` of every step.
  """

  num_proposals: int = paper.NUM_PROPOSALS
  num_steps: int = paper.NUM_TRAIN_TIMESTEPS
  stepper: Stepper = dataclasses.field(default_factory=DDPMStep)
  use_dspcfg: bool = True
  use_kinematic_extrap: bool = True
  guidance: PFGSchedule = dataclasses.field(default_factory=PFGSchedule)
  selection: str = "medoid"
  trace: bool = False

  def __post_init__(self):
    if not callable(self.stepper):
      raise ValueError(
        f"stepper must be a Stepper such as DDPMStep() or DDIMStep(), got {self.stepper!r}"
      )
    if self.selection not in SELECTIONS:
      raise ValueError(
        f"selection must be one of {SELECTIONS} without a scorer, got {self.selection!r}"
      )
    if self.num_proposals < 1:
      raise ValueError(f"num_proposals must be >= 1, got {self.num_proposals}")
    if self.num_steps < 1:
      raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")


@struct.dataclass
class SamplerTrace:
  """Every step of a sampler run, i = 0 .. S - 1 (0 the noisiest).

  Attributes:
    actions: (S, B, P, T, C) the sample after step i (actions[-1] is the final a_0).
    x0: (S, B, P, T, C) Tweedie's estimate of a_0 from step i's guided noise estimate.
    w_kin: (S,) the kinematic weight applied at step i (0 where the branch is off).
    w_tw: (S,) the Tweedie weight applied at step i (0 where the branch is off).
  """

  actions: Array
  x0: Array
  w_kin: Array
  w_tw: Array

  def trajectories(self, traj_mean, traj_std, *, source: str = "x0") -> Array:
    """(S, B, P, T, 3) poses after every step: Tweedie's estimates ("x0") or the samples.

    Args:
      traj_mean, traj_std: the model's action normalisation (`DriveFuture.traj_mean/std`).
      source: "x0" (what the Tweedie branch conditions on) or "sample" (the noisy a_s).
    """
    if source not in ("x0", "sample"):
      raise ValueError(f"source must be 'x0' or 'sample', got {source!r}")
    return action_to_trajectory(self.x0 if source == "x0" else self.actions, traj_mean, traj_std)


@struct.dataclass
class SamplerOutput:
  """What the sampler returns.

  Attributes:
    proposals: (B, P, T, 3) trajectories (x, y, heading).
    selected: (B, T, 3) the selected trajectory.
    selected_index: (B,) the index of the medoid among the P (the selected proposal under
      `selection="medoid"`; the proposal nearest the mean under `"mean"`).
    actions: (B, P, T, C) the final a_0.
    trace: a `SamplerTrace` when `SamplerConfig.trace`, else None.
  """

  proposals: Array
  selected: Array
  selected_index: Array
  actions: Array
  trace: SamplerTrace | None = None


def select_medoid(trajectories: Array) -> Array:
  """Index of the proposal closest (summed L2 over poses) to the mean: (B, P, T, 3) -> (B,)."""
  xy = trajectories[..., :2]
  dist = jnp.linalg.norm(xy - xy.mean(axis=1, keepdims=True), axis=-1).sum(-1)
  return jnp.argmin(dist, axis=1)


def mean_trajectory(trajectories: Array) -> Array:
  """The proposals' mean pose per step, headings averaged on the circle: (B, P, T, 3) -> (B, T, 3)."""
  xy = trajectories[..., :2].mean(axis=1)
  h = trajectories[..., 2]
  heading = jnp.arctan2(jnp.sin(h).mean(axis=1), jnp.cos(h).mean(axis=1))
  return jnp.concatenate([xy, heading[..., None]], axis=-1)


# ---------------------------------------------------------------------------------------------
# Which branches, and the step-invariant work


@dataclasses.dataclass(frozen=True, kw_only=True)
class Branches:
  """The noise predictions a denoising step can make (static: fixed by model and config).

  Attributes:
    future: the planner conditions on future latents (`model.use_wm_to_dit`).
    pfg: three-branch guidance (`guided_noise` mixes null, kinematic and Tweedie branches);
      otherwise every step makes one prediction, `single_branch`.
    kinematic: the kinematic source: with `pfg` the null + kinematic branch on steps with
      w_kin > 0; without, the single branch conditions on Z_kin instead of Z_null.
  """

  future: bool
  pfg: bool
  kinematic: bool


def branches_of(model: DriveFuture, config: SamplerConfig) -> Branches:
  """The branches the sampler runs for a model and a config."""
  future = bool(model.use_wm_to_dit)
  return Branches(
    future=future,
    pfg=config.use_dspcfg and future,
    kinematic=config.use_kinematic_extrap and future,
  )


@struct.dataclass
class SceneContext:
  """Step-invariant inputs of the denoising steps, computed once per scene (`scene_context`).

  Attributes:
    scene_kv: the planner's keys/values of Z_t per DiT block, [((B, N, H, Dh),) * 2].
    wm_kv: the world model's keys/values of Z_t per layer [((B, N, H, Dh),) * 2] (the Tweedie
      branch's f_psi), or None without future conditioning.
    null_kin_kv: the planner's keys/values of [Z_null, Z_kin] per block,
      [((B, 2, K, H, Dh),) * 2], or None.
    null_kv: those of Z_null alone, [((B, 1, K, H, Dh),) * 2], or None.
    kin_kv: those of Z_kin alone, [((B, 1, K, H, Dh),) * 2], or None.
  """

  scene_kv: list[KV]
  wm_kv: list[KV] | None = None
  null_kin_kv: list[KV] | None = None
  null_kv: list[KV] | None = None
  kin_kv: list[KV] | None = None


def scene_context(model: DriveFuture, z_t: Array, ego_motion: Array) -> SceneContext:
  """The step-invariant work of sampling, once per scene.

  Args:
    model: the DriveFuture module.
    z_t: scene latents Z_t, (B, N, D).
    ego_motion: (B, 4) ego velocity (vx, vy) and acceleration (ax, ay) for tau^kin.

  Returns:
    `SceneContext`; its future fields are None when the planner ignores future latents.
  """
  planner = model.planner
  scene_kv = planner.scene_kv(z_t)
  if not model.use_wm_to_dit:
    return SceneContext(scene_kv=scene_kv)
  b = z_t.shape[0]
  wm = model.world_model
  wm_kv = wm.scene_kv(z_t)
  kin_traj = kinematic_rollout(ego_motion[:, :2], ego_motion[:, 2:], horizon=model.horizon)
  e_null = model.tokenizer.null((b, 1))
  e_kin = model.tokenizer(kin_traj)[:, None]
  z_two = wm.predict(wm_kv, jnp.concatenate([e_null, e_kin], axis=1))  # (B, 2, K, D)
  null_kin_kv = planner.future_kv(z_two)
  return SceneContext(
    scene_kv=scene_kv,
    wm_kv=wm_kv,
    null_kin_kv=null_kin_kv,
    null_kv=[(k[:, :1], v[:, :1]) for k, v in null_kin_kv],
    kin_kv=[(k[:, 1:], v[:, 1:]) for k, v in null_kin_kv],
  )


def _require_future(ctx: SceneContext, branch: str) -> None:
  if ctx.null_kin_kv is None:
    raise ValueError(
      f"the {branch} branch needs future latents, and this SceneContext has none (the model "
      "was built with use_wm=False or use_wm_to_dit=False); use single_branch"
    )


# ---------------------------------------------------------------------------------------------
# The branches of one step


def single_branch(
  model: DriveFuture, ctx: SceneContext, a_s: Array, e_s: Array, *, kinematic: bool
) -> Array:
  """The one noise prediction of a step without PFG.

  Conditioned on Z_kin (`kinematic`) or Z_null, or unconditioned (plain DDPM) when the planner
  ignores future latents.

  Args:
    model: the DriveFuture module.
    ctx: `scene_context(...)`.
    a_s: noisy actions, (B, P, T, C).
    e_s: timestep embedding `model.planner.time_embedding(t)`, (D,).
    kinematic: condition on Z_kin rather than Z_null.

  Returns:
    eps, (B, P, T, C).
  """
  if ctx.null_kin_kv is None:
    future_kv = None
  else:
    future_kv = ctx.kin_kv if kinematic else ctx.null_kv
  return model.planner.predict_noise(a_s, e_s, ctx.scene_kv, future_kv)


def null_branch(model: DriveFuture, ctx: SceneContext, a_s: Array, e_s: Array) -> Array:
  """eps_null: the prediction under the null future latent Z_null (one latent per scene).

  Args: as `single_branch`. Returns: (B, P, T, C).
  """
  _require_future(ctx, "null")
  return model.planner.predict_noise(a_s, e_s, ctx.scene_kv, ctx.null_kv)


def null_kin_branch(
  model: DriveFuture, ctx: SceneContext, a_s: Array, e_s: Array
) -> tuple[Array, Array]:
  """(eps_null, eps_kin) in one DiT call of 2P rows per scene, under Z_null and Z_kin.

  Args: as `single_branch`. Returns: two (B, P, T, C).
  """
  _require_future(ctx, "null + kinematic")
  p = a_s.shape[1]
  both = model.planner.predict_noise(
    jnp.concatenate([a_s, a_s], axis=1), e_s, ctx.scene_kv, ctx.null_kin_kv
  )
  return both[:, :p], both[:, p:]


def tweedie_branch(
  model: DriveFuture,
  ctx: SceneContext,
  a_s: Array,
  e_s: Array,
  eps_null: Array,
  t: Array,
  *,
  schedule: DDPMSchedule,
) -> Array:
  """eps_tw: the prediction under Z_tw = f_psi(Z_t; phi_tau(cumsum(a0_hat))) (eq. tweedie).

  a0_hat is Tweedie's estimate of a_0 from eps_null; each proposal gets its own future latent.

  Args:
    model, ctx, a_s, e_s: as `single_branch`.
    eps_null: `null_branch(...)`, (B, P, T, C).
    t: the step's timestep, scalar int32.
    schedule: the DDPM schedule (for a0_hat).

  Returns:
    (B, P, T, C).
  """
  _require_future(ctx, "Tweedie")
  a0 = schedule.tweedie_x0(a_s, eps_null, t)
  e_tw = model.tokenizer(action_to_trajectory(a0, model.traj_mean, model.traj_std))  # (B,P,T,D)
  z_tw = model.world_model.predict(ctx.wm_kv, e_tw)  # (B, P, K, D)
  return model.planner.predict_noise(a_s, e_s, ctx.scene_kv, model.planner.future_kv(z_tw))


def pfg_combine(eps_null: Array, eps_kin: Array, eps_tw: Array, w_kin: Array, w_tw: Array) -> Array:
  """eps = eps_null + w_kin (eps_kin - eps_null) + w_tw (eps_tw - eps_null) (eq. pfg_combine).

  eps_*: (B, P, T, C); w_kin, w_tw: scalars (this step's weights).
  """
  return eps_null + w_kin * (eps_kin - eps_null) + w_tw * (eps_tw - eps_null)


def guided_noise(
  model: DriveFuture,
  ctx: SceneContext,
  a_s: Array,
  t: Array,
  w_kin: Array,
  w_tw: Array,
  *,
  schedule: DDPMSchedule,
  branches: Branches,
) -> Array:
  """One step's noise estimate: the branches `branches` names, skipped where weights are 0.

  Args:
    model, ctx, a_s: as `single_branch`.
    t: the step's timestep, scalar int32.
    w_kin, w_tw: this step's weights, scalars (ignored without PFG).
    schedule: the DDPM schedule.
    branches: `branches_of(model, config)`.

  Returns:
    eps, (B, P, T, C).
  """
  e_s = model.planner.time_embedding(t)
  if not branches.pfg:
    return single_branch(model, ctx, a_s, e_s, kinematic=branches.kinematic)

  def null_only():
    e = null_branch(model, ctx, a_s, e_s)
    return e, e

  if branches.kinematic:
    eps_null, eps_kin = jax.lax.cond(
      w_kin > 0, lambda: null_kin_branch(model, ctx, a_s, e_s), null_only
    )
  else:
    eps_null, eps_kin = null_only()
  eps_tw = jax.lax.cond(
    w_tw > 0,
    lambda: tweedie_branch(model, ctx, a_s, e_s, eps_null, t, schedule=schedule),
    lambda: eps_null,
  )
  return pfg_combine(eps_null, eps_kin, eps_tw, w_kin, w_tw)


# ---------------------------------------------------------------------------------------------
# The sampler


def applied_weights(weights: StepWeights, branches: Branches) -> StepWeights:
  """The weights a run applies: w_kin zero without the kinematic branch, both zero without PFG."""
  zeros = jnp.zeros_like(weights.w_kin)
  if not branches.pfg:
    return StepWeights(w_kin=zeros, w_tw=jnp.zeros_like(weights.w_tw))
  return StepWeights(w_kin=weights.w_kin if branches.kinematic else zeros, w_tw=weights.w_tw)


def _step_noise(keys: Array, i: Array, shape: tuple[int, ...]) -> Array:
  """Standard normal noise of step i, (B, *shape): scene b draws from fold_in(keys[b], i)."""
  return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, i), shape))(keys)


def pfg_sample(
  model: DriveFuture,
  z_t: Array,
  ego_motion: Array,
  keys: Array,
  weights: StepWeights | None = None,
  *,
  schedule: DDPMSchedule,
  config: SamplerConfig,
) -> SamplerOutput:
  """Samples P proposals per scene with Progressive Foresight Guidance.

  Args:
    model: the DriveFuture module (parameters only; call under jit, see `make_sample_fn`).
    z_t: scene latents Z_t, (B, N, D).
    ego_motion: (B, 4) ego velocity (vx, vy) and acceleration (ax, ay) for tau^kin.
    keys: (B,) PRNG keys, one per scene, so a scene's proposals do not depend on its batch.
    weights: per-step weights, (S,) each (a jit argument: a new schedule reuses the compiled
      sampler); None: `step_weights(config.guidance, config.num_steps)`.
    schedule: the DDPM schedule the model was trained with.
    config: sampler settings.

  Returns:
    SamplerOutput.
  """
  s = config.num_steps
  if weights is None:
    weights = step_weights(config.guidance, s)
  branches = branches_of(model, config)
  weights = applied_weights(weights.validate(s), branches)
  p, t_len, c = config.num_proposals, model.horizon, 4
  ctx = scene_context(model, z_t, ego_motion)
  timesteps = jnp.asarray(schedule.inference_timesteps(s))
  a_init = _step_noise(keys, s, (p, t_len, c))

  def step(a, inputs):
    i, t, t_prev, w_kin, w_tw = inputs
    eps = guided_noise(model, ctx, a, t, w_kin, w_tw, schedule=schedule, branches=branches)
    a_next = config.stepper(schedule, a, eps, t, t_prev, _step_noise(keys, i, (p, t_len, c)))
    out = (a_next, schedule.tweedie_x0(a, eps, t)) if config.trace else None
    return a_next, out

  xs = (jnp.arange(s), timesteps[:-1], timesteps[1:], weights.w_kin, weights.w_tw)
  a_final, ys = jax.lax.scan(step, a_init, xs)
  proposals = action_to_trajectory(a_final, model.traj_mean, model.traj_std)
  idx = select_medoid(proposals)
  if config.selection == "mean":
    selected = mean_trajectory(proposals)
  else:
    selected = jnp.take_along_axis(proposals, idx[:, None, None, None], axis=1)[:, 0]
  trace = None
  if config.trace:
    trace = SamplerTrace(actions=ys[0], x0=ys[1], w_kin=weights.w_kin, w_tw=weights.w_tw)
  return SamplerOutput(
    proposals=proposals, selected=selected, selected_index=idx, actions=a_final, trace=trace
  )


def make_sample_fn(graphdef: nnx.GraphDef, *, schedule: DDPMSchedule, config: SamplerConfig):
  """`sample(params, images, status, ego_motion, keys, weights=None) -> SamplerOutput`, jitted.

  Encodes the scenes (Z_t) and samples; parameters and weights pass through `jax.jit` as
  pytrees, so calls with other `StepWeights` of the same S reuse one compiled program.

  Args:
    graphdef: from `nnx.split(model)`.
    schedule: the DDPM schedule.
    config: sampler settings (static); `weights=None` samples under `config.guidance`.
  """
  default_weights = step_weights(config.guidance, config.num_steps)
  run = _sample_program(graphdef, schedule, config)

  def sample(params, images, status, ego_motion, keys, weights: StepWeights | None = None):
    weights = default_weights if weights is None else weights
    return run(params, images, status, ego_motion, keys, weights)

  return sample


@functools.lru_cache(maxsize=16)
def _sample_program(graphdef: nnx.GraphDef, schedule: DDPMSchedule, config: SamplerConfig):
  """The jitted encode-and-sample of `make_sample_fn`, kept per process: samplers made again
  for the same model and settings (each evaluation, each notebook cell) reuse its programs."""

  @jax.jit
  def run(params, images, status, ego_motion, keys, weights):
    model = nnx.merge(graphdef, params)
    z_t, _ = model.encode(images, status)
    return pfg_sample(model, z_t, ego_motion, keys, weights, schedule=schedule, config=config)

  return run
