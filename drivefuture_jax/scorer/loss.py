"""The scorer's loss (GTRS `hydra_kd_imi_agent_loss_dropout`) and vocabulary dropout.

L = sum_m w_m BCE(logit_m, target_m) + w_imi CE(imi, softmax(-d / sigma)),

BCE averaged over scenes and candidates, with weights NC 3, DAC 3, TTC 4, EP 2, DDC 1, LK 2,
TL 3 (EP's target is continuous in [0, 1], BCE all the same); NC's and DDC's 0.5 count as 0.
The imitation target of candidate i is a softmax over the candidates of
-d_i / sigma, d_i = sum over the 8 poses at 2 Hz and over (x, y, heading) of
(vocab_i - gt)^2 (GTRS sums the heading's raw difference too), sigma = 0.5.

Vocabulary dropout: each training step scores a random half of the vocabulary
(`vocabulary_dropout(key, V)`), with the targets' matching columns.

Shapes by name: B scenes, K candidates (after dropout), T2 = 8 poses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import optax

from drivefuture_jax.scorer import IMITATION, METRICS, THREE_VALUED

Array = jax.Array


@dataclasses.dataclass(frozen=True, kw_only=True)
class LossWeights:
  """Weights of the scorer's loss terms (GTRS-Dense's `trajectory_pdm_weight`)."""

  no_at_fault_collisions: float = 3.0
  drivable_area_compliance: float = 3.0
  time_to_collision_within_bound: float = 4.0
  ego_progress: float = 2.0
  driving_direction_compliance: float = 1.0
  lane_keeping: float = 2.0
  traffic_light_compliance: float = 3.0
  imitation: float = 1.0

  def __post_init__(self):
    for f in dataclasses.fields(self):
      value = float(getattr(self, f.name))
      if not value >= 0:
        raise ValueError(f"LossWeights.{f.name} must be >= 0, got {value!r}")
      object.__setattr__(self, f.name, value)


def imitation_target(vocab_2hz: Array, trajectory: Array, *, sigma: float = 0.5) -> Array:
  """Soft imitation labels: softmax over candidates of -||vocab_i - gt||^2 / sigma.

  Args:
    vocab_2hz: (K, T2, 3) candidates shared by all scenes, or (B, K, T2, 3); at 2 Hz.
    trajectory: (B, T2, 3) the human trajectory.
    sigma: temperature (GTRS: 0.5).

  Returns:
    (B, K) float32 probabilities (each row sums to 1).
  """
  diff = jnp.asarray(vocab_2hz, jnp.float32) - jnp.asarray(trajectory, jnp.float32)[:, None]
  return jax.nn.softmax(-jnp.sum(diff**2, axis=(-2, -1)) / sigma, axis=-1)


def vocabulary_dropout(key: Array, size: int, *, keep: float = 0.5) -> Array:
  """A random subset of the vocabulary for one training step.

  Args:
    key: PRNG key (fold the step in first).
    size: V.
    keep: fraction kept (GTRS: 0.5); static.

  Returns:
    (round(keep V),) int32 distinct indices in [0, V), in random order.
  """
  if not 0.0 < keep <= 1.0:
    raise ValueError(f"vocabulary dropout keeps a fraction in (0, 1], got {keep}")
  count = max(1, int(round(keep * size)))
  return jax.random.permutation(key, size)[:count].astype(jnp.int32)


def binary_targets(targets: Mapping[str, Array]) -> dict[str, Array]:
  """The BCE targets: float32, NC's and DDC's 0.5 as 0."""
  out = {}
  for k in METRICS:
    t = jnp.asarray(targets[k], jnp.float32)
    out[k] = jnp.where(t == 0.5, 0.0, t) if k in THREE_VALUED else t
  return out


def scorer_loss(
  logits: Mapping[str, Array],
  targets: Mapping[str, Array],
  imitation: Array,
  *,
  weights: LossWeights = LossWeights(),
  mask: Array | None = None,
) -> tuple[Array, dict[str, Array]]:
  """The weighted scorer loss.

  Args:
    logits: `METRICS` and `IMITATION` logits, (B, K) each.
    targets: `METRICS` sub-scores of the same candidates, (B, K) each.
    imitation: (B, K) soft imitation labels (`imitation_target`).
    weights: loss weights.
    mask: (B,) bool, scenes that count (e.g. `has_trajectory`); None for all.

  Returns:
    (scalar loss, metrics): `loss`, each weighted term as `<metric>_loss` and `imitation_loss`.
  """
  b = imitation.shape[0]
  m = jnp.ones((b,), jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
  denom = jnp.maximum(m.sum(), 1.0)
  bt = binary_targets(targets)
  metrics = {}
  total = jnp.zeros((), jnp.float32)
  for k in METRICS:
    bce = optax.sigmoid_binary_cross_entropy(jnp.asarray(logits[k], jnp.float32), bt[k])
    term = getattr(weights, k) * jnp.sum(bce.mean(-1) * m) / denom
    metrics[f"{k}_loss"] = term
    total = total + term
  log_p = jax.nn.log_softmax(jnp.asarray(logits[IMITATION], jnp.float32), axis=-1)
  ce = -jnp.sum(imitation * log_p, axis=-1)
  metrics["imitation_loss"] = weights.imitation * jnp.sum(ce * m) / denom
  total = total + metrics["imitation_loss"]
  metrics["loss"] = total
  return total, metrics
