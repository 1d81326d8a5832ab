"""Future Alignment Adapter and LatentAlign (paper Sec. 3.2).

Z_tilde = MHA(LN(Z_hat), Z_fut, Z_fut): one multi-head cross-attention with the predicted future
latent as queries and the stop-gradient future BEV tokens as keys and values, with no residual
path from Z_hat, so the grounded condition is a pure selection of future evidence (App. B.5).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from drivefuture_jax.models.layers import MultiHeadAttention, layer_norm

Array = jax.Array


class FutureAlignmentAdapter(nnx.Module):
  """Z_tilde_{t+T} = MHA(LN(Z_hat_{t+T}), Z_{t+T}, Z_{t+T})."""

  def __init__(self, d_model: int, num_heads: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
    self.norm = layer_norm(d_model, rngs)
    self.attn = MultiHeadAttention(d_model, num_heads, rngs=rngs, dtype=dtype)

  def __call__(self, z_hat: Array, z_future: Array) -> Array:
    """z_hat: (B, K, D) predicted future latent; z_future: (B, M, D) future BEV tokens -> (B, K, D).

    The caller passes `z_future` through `jax.lax.stop_gradient` (the future branch is not a
    shortcut for the encoder); see `planning_condition`.
    """
    return self.attn(self.norm(z_hat), z_future)


def planning_condition(
  z_hat: Array, z_tilde: Array | None, has_future: Array | None, alpha: Array | float
) -> Array:
  """The annealed planning condition Z~^c_{t+T} (paper eqs. cfut_mask and latentalign_anneal).

  Z^c = Z_tilde where a future frame exists, Z_hat otherwise; Z~^c = alpha Z^c + (1 - alpha) Z_hat.

  Args:
    z_hat: (B, K, D) predicted future latent.
    z_tilde: (B, K, D) adapter output, or None when the adapter is off (`use_interact=False`).
    has_future: (B,) bool, which samples have a future frame.
    alpha: LatentAlign weight alpha(e), scalar.

  Returns:
    (B, K, D).
  """
  if z_tilde is None:
    return z_hat
  z_c = jnp.where(has_future[:, None, None], z_tilde, z_hat)
  return alpha * z_c + (1.0 - alpha) * z_hat


def pooled_grid(bev_grid: tuple[int, int], num_queries: int) -> tuple[int, int]:
  """The (gh, gw) grid of K = gh * gw cells that the (Hq, Wq) BEV query grid pools onto evenly.

  Of the factorisations with gh | Hq and gw | Wq, the one closest in aspect to the BEV grid (the
  paper's q_s in {4, 16, 64} on its 8 x 8 grid: 2 x 2, 4 x 4, 8 x 8).
  """
  hq, wq = bev_grid
  options = [
    (gh, num_queries // gh)
    for gh in range(1, num_queries + 1)
    if num_queries % gh == 0 and hq % gh == 0 and wq % (num_queries // gh) == 0
  ]
  if not options:
    raise ValueError(
      f"{num_queries} future queries (model.wm_queries) do not tile the {hq} x {wq} BEV query "
      "grid (model.bev_grid), which the MSE future target pools onto; choose wm_queries = gh * gw "
      f"with gh dividing {hq} and gw dividing {wq}"
    )
  return min(options, key=lambda g: abs(math.log(g[0] / g[1]) - math.log(hq / wq)))


def pooled_future_target(z_future: Array, bev_grid: tuple[int, int], num_queries: int) -> Array:
  """The MSE ablation's regression target: the future BEV tokens averaged onto K cells.

  Args:
    z_future: (B, Hq * Wq, D) future BEV tokens, row-major over the BEV query grid.
    bev_grid: (Hq, Wq).
    num_queries: K, the predicted future latent's tokens.

  Returns:
    (B, K, D): cell k of the `pooled_grid` (row-major) is the mean of the tokens it covers.
  """
  hq, wq = bev_grid
  gh, gw = pooled_grid(bev_grid, num_queries)
  b, _, d = z_future.shape
  z = z_future.reshape(b, gh, hq // gh, gw, wq // gw, d)
  return z.mean(axis=(2, 4)).reshape(b, gh * gw, d)


def latent_align_alpha(
  epoch: Array | float,
  *,
  total_epochs: float,
  beta: float,
  e0_fraction: float = 0.83,
  force_alpha_one: bool = False,
) -> Array:
  """alpha(e) = 1 - sigmoid(beta (e - e0)), e0 = e0_fraction * E (paper eq. app_alpha_code).

  Args:
    epoch: fractional epoch e (step / steps_per_epoch).
    total_epochs: E, the configured number of epochs.
    beta: slope per epoch (design choice 3).
    e0_fraction: rho_E, the inflection point as a fraction of E.
    force_alpha_one: keep the oracle future condition throughout training (ablation switch).

  Returns:
    alpha as a float32 scalar.
  """
  if force_alpha_one:
    return jnp.ones((), jnp.float32)
  e0 = e0_fraction * total_epochs
  return 1.0 - jax.nn.sigmoid(beta * (jnp.asarray(epoch, jnp.float32) - e0))
