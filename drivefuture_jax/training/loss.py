"""DriveFuture training objective (paper Sec. 3.4, App. B.8, Alg. 1).

L = lambda_plan L_plan + lambda_bev L_bev with the DDPM noise-prediction loss L_plan under the
annealed future condition, and a 7-class BEV cross-entropy L_bev. The world model's trajectory
intent comes from one of three sources per sample (conditioning-source randomisation):
phi_tau(tau_gt) w.p. p_gt, phi_tau(tau_kin) w.p. p_kin, E_null w.p. p_null.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import optax

from drivefuture_jax import paper
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.models.adapter import planning_condition, pooled_future_target
from drivefuture_jax.models.drivefuture import DriveFuture
from drivefuture_jax.models.trajectory_tokenizer import kinematic_rollout, trajectory_to_action

Array = jax.Array

SOURCE_GT, SOURCE_KIN, SOURCE_NULL = 0, 1, 2
FUTURE_SUPERVISION = ("implicit", "mse")
"""How the predicted future latent learns from the future frame: through the adapter and
LatentAlign (the paper's), or by regression onto the pooled future BEV tokens (Table 4, MSE)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class LossConfig:
  """Static settings of the objective (the paper's defaults)."""

  p_gt: float = paper.P_GT
  p_kin: float = paper.P_KIN
  p_null: float = paper.P_NULL
  lambda_plan: float = paper.LAMBDA_PLAN
  lambda_bev: float = paper.LAMBDA_BEV
  future_supervision: str = "implicit"
  lambda_future: float = 1.0
  noise_samples: int = 1
  """(timestep, noise) pairs drawn per scene for L_plan (ours; the paper draws one). The scene
  is encoded once and its K noisy copies share Z_t and the planning condition, so the planner's
  gradient averages K draws of the DDPM expectation for the cost of K denoiser passes."""

  def __post_init__(self):
    probs = (self.p_gt, self.p_kin, self.p_null)
    if min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
      raise ValueError(f"p_gt, p_kin, p_null must be >= 0 and sum to 1, got {probs}")
    if self.future_supervision not in FUTURE_SUPERVISION:
      raise ValueError(
        f"train.future_supervision must be one of {FUTURE_SUPERVISION}, got "
        f"{self.future_supervision!r}"
      )
    if not isinstance(self.noise_samples, int) or self.noise_samples < 1:
      raise ValueError(f"train.noise_samples must be an integer >= 1, got {self.noise_samples!r}")
    if self.lambda_future < 0:
      raise ValueError(f"train.lambda_future must be >= 0, got {self.lambda_future}")


def check_future_supervision(
  *, use_wm: bool, use_wm_to_dit: bool, use_interact: bool, future_supervision: str
) -> None:
  """Refuses the combinations that would train a world model nothing learns from.

  With implicit supervision the world model learns only through the planner's condition, so
  `use_wm=True, use_wm_to_dit=False` would train it on nothing; with MSE supervision it learns
  from the regression (the classic "future as a prediction target" world model), so that
  combination is the auxiliary-task ablation. The MSE row replaces the adapter's implicit
  constraint, so it does not combine with `use_interact`.
  """
  if not use_wm:
    return
  if future_supervision == "implicit" and not use_wm_to_dit:
    raise ValueError(
      "model.use_wm=True with model.use_wm_to_dit=False trains a world model whose output "
      "nothing uses under implicit future supervision; set model.use_wm=False (no world "
      "model), model.use_wm_to_dit=True, or train.future_supervision='mse' (the world model as "
      "an auxiliary prediction target)"
    )
  if future_supervision == "mse" and use_interact:
    raise ValueError(
      "train.future_supervision='mse' replaces the implicit constraint of the future alignment "
      "adapter (paper Table 4, row MSE); set model.use_interact=False with it"
    )


@chex.dataclass(frozen=True)
class Batch:
  """A training batch (device arrays).

  images: (B, F, V, H, W, 3) uint8, frames (t, t - 0.5 s), views (front, rear).
  status: (B, 8) float32 driving command one-hot (4), velocity (2), acceleration (2).
  ego_motion: (B, 4) float32 (vx, vy, ax, ay) for the kinematic rollout.
  trajectory: (B, T, 3) float32 future poses (x, y, heading), current rear-axle frame.
  bev_labels: (B, Hb, Wb) int32 class per BEV cell.
  future_images: (B, V, H, W, 3) uint8 panoramas at t + t_f.
  has_future: (B,) bool.
  """

  images: Array
  status: Array
  ego_motion: Array
  trajectory: Array
  bev_labels: Array
  future_images: Array
  has_future: Array

  def validate(self) -> None:
    b = self.images.shape[0]
    chex.assert_rank(self.images, 6)
    chex.assert_shape(self.status, (b, 8))
    chex.assert_shape(self.ego_motion, (b, 4))
    chex.assert_shape(self.trajectory, (b, None, 3))
    chex.assert_rank(self.bev_labels, 3)
    chex.assert_shape(self.future_images, (b, *self.images.shape[2:]))
    chex.assert_shape(self.has_future, (b,))


def sample_sources(key: Array, batch_size: int, cfg: LossConfig) -> Array:
  """Conditioning source per sample: 0 = GT, 1 = kinematic, 2 = null; (B,) int32."""
  logits = jnp.log(jnp.asarray([cfg.p_gt, cfg.p_kin, cfg.p_null]) + 1e-30)
  return jax.random.categorical(key, logits, shape=(batch_size,)).astype(jnp.int32)


def trajectory_intent(model: DriveFuture, batch: Batch, sources: Array) -> Array:
  """E_tau per sample by source (paper eq. multi_src_dropout): (B, T, D)."""
  b = batch.trajectory.shape[0]
  kin = kinematic_rollout(batch.ego_motion[:, :2], batch.ego_motion[:, 2:], horizon=model.horizon)
  e_gt = model.tokenizer(batch.trajectory)
  e_kin = model.tokenizer(kin)
  e_null = model.tokenizer.null((b,))
  s = sources[:, None, None]
  return jnp.where(s == SOURCE_GT, e_gt, jnp.where(s == SOURCE_KIN, e_kin, e_null))


def bev_cross_entropy(logits: Array, labels: Array) -> Array:
  """Mean 7-class cross-entropy over BEV cells (paper eq. app_bev_loss)."""
  return optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()


def drivefuture_loss(
  model: DriveFuture,
  batch: Batch,
  key: Array,
  *,
  alpha: Array | float,
  schedule: DDPMSchedule,
  cfg: LossConfig,
) -> tuple[Array, dict[str, Array]]:
  """The training loss of one batch (Alg. 1).

  Args:
    model: DriveFuture.
    batch: a Batch.
    key: PRNG key for sources, timesteps and noise.
    alpha: LatentAlign alpha(e) at the current fractional epoch.
    schedule: DDPM schedule.
    cfg: loss settings.

  Returns:
    (loss, metrics) with metrics loss, plan, bev, alpha, and future (the MSE term) under
    `future_supervision="mse"`.
  """
  check_future_supervision(
    use_wm=model.use_wm,
    use_wm_to_dit=model.use_wm_to_dit,
    use_interact=model.use_interact,
    future_supervision=cfg.future_supervision,
  )
  k_src, k_t, k_eps = jax.random.split(key, 3)
  b = batch.trajectory.shape[0]
  z_t, bev_logits = model.encode(batch.images, batch.status)
  l_bev = bev_cross_entropy(bev_logits, batch.bev_labels)
  extra = {}

  z_cond = None
  if model.use_wm:
    e_tau = trajectory_intent(model, batch, sample_sources(k_src, b, cfg))
    z_hat = model.world_model(z_t, e_tau)
    z_tilde = None
    if model.use_interact or cfg.future_supervision == "mse":
      z_future = jax.lax.stop_gradient(model.encode_future(batch.future_images))
    if model.use_interact:
      z_tilde = model.adapter(z_hat, z_future)
    if cfg.future_supervision == "mse":
      target = pooled_future_target(z_future, model.encoder.bev_grid, z_hat.shape[1])
      per_sample = jnp.mean((z_hat.astype(jnp.float32) - target.astype(jnp.float32)) ** 2, (1, 2))
      weight = batch.has_future.astype(jnp.float32)
      extra["future"] = jnp.sum(per_sample * weight) / jnp.maximum(weight.sum(), 1.0)
    if model.use_wm_to_dit:
      z_cond = planning_condition(z_hat, z_tilde, batch.has_future, alpha)

  a0 = trajectory_to_action(batch.trajectory, model.traj_mean, model.traj_std)
  k = cfg.noise_samples
  if k > 1:  # K noisy copies per scene, scene-major: rows (scene, draw)
    a0, z_t, z_cond = (
      None if x is None else jnp.repeat(x, k, axis=0) for x in (a0, z_t, z_cond)
    )
  t = jax.random.randint(k_t, (b * k,), 0, schedule.num_train_timesteps)
  eps = jax.random.normal(k_eps, a0.shape)
  a_s = schedule.q_sample(a0, t, eps)
  eps_hat = model.planner(a_s, t, z_t, z_cond)
  l_plan = jnp.mean((eps - eps_hat) ** 2)
  loss = cfg.lambda_plan * l_plan + cfg.lambda_bev * l_bev
  if "future" in extra:
    loss = loss + cfg.lambda_future * extra["future"]
  return loss, {"loss": loss, "plan": l_plan, "bev": l_bev, "alpha": jnp.asarray(alpha), **extra}
