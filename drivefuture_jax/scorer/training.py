"""Training the scorer: a pure train step and a small loop over a feature cache and its targets.

`make_scorer_train_step` builds `train_step(state, batch, vocabulary) -> (state, metrics)` (jit
it where it is called, donating the state): the step's key is `fold_in(state.rng, state.step)`,
from which the vocabulary dropout draws the half of the vocabulary scored this step; the targets'
matching columns and the imitation labels of those entries follow. The state is the planner's
`training.state.TrainState` (params, optax state, step, rng), so checkpoints use the same code.

`ScorerData` joins a `data.cache.FeatureCache` (images, status, human trajectory) with a
`targets.TargetStore` (sub-scores per vocabulary entry) by token and yields numpy batches;
`train_scorer` runs epochs of steps over it. Nothing here reads a config
(`drivefuture_jax.runs.scorer` maps `config.scorer.*` to `ScorerTrainConfig`).

Shapes by name: B scenes, V vocabulary entries, K = keep V scored per step, F frames, Vw views.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.scorer import METRICS
from drivefuture_jax.scorer.loss import (
  LossWeights,
  imitation_target,
  scorer_loss,
  vocabulary_dropout,
)
from drivefuture_jax.scorer.select import SelectionWeights, selection_score, to_2hz
from drivefuture_jax.training.state import TrainState

Array = jax.Array


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScorerTrainConfig:
  """Settings of scorer training (defaults: GTRS-Dense's recipe).

  Attributes:
    learning_rate: Adam's learning rate (GTRS: 2e-4).
    optimizer: "adam", "adamw" or "sgd".
    grad_clip: global-norm clip; 0 disables it (GTRS does not clip).
    batch_size: scenes per step on one device (GTRS: 22 per GPU).
    epochs: passes over the training scenes (GTRS: 20).
    vocab_keep: fraction of the vocabulary scored each step (GTRS: 0.5).
    sigma: imitation temperature (GTRS: 0.5).
    weights: loss weights.
    seed: parameter-independent randomness (dropout, shuffling).
    log_every: steps between history entries.
  """

  learning_rate: float = 2e-4
  optimizer: str = "adam"
  grad_clip: float = 0.0
  batch_size: int = 22
  epochs: int = 20
  vocab_keep: float = 0.5
  sigma: float = 0.5
  weights: LossWeights = LossWeights()
  seed: int = 0
  log_every: int = 10

  def __post_init__(self):
    if not self.learning_rate > 0:
      raise ValueError(f"scorer learning_rate must be positive, got {self.learning_rate}")
    if self.batch_size < 1 or self.epochs < 1 or self.log_every < 1:
      raise ValueError(
        "scorer batch_size, epochs and log_every must be >= 1, got "
        f"{self.batch_size}, {self.epochs}, {self.log_every}"
      )
    if not 0.0 < self.vocab_keep <= 1.0 or not self.sigma > 0:
      raise ValueError(
        f"scorer vocab_keep must be in (0, 1] and sigma > 0, got {self.vocab_keep}, {self.sigma}"
      )


OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}


def scorer_optimizer(config: ScorerTrainConfig) -> optax.GradientTransformation:
  """Adam at a constant rate (GTRS's recipe), after an optional global-norm clip."""
  if config.optimizer not in OPTIMIZERS:
    raise ValueError(
      f"scorer optimizer must be one of {sorted(OPTIMIZERS)}, got {config.optimizer!r}"
    )
  parts = [optax.clip_by_global_norm(config.grad_clip)] if config.grad_clip > 0 else []
  return optax.chain(*parts, OPTIMIZERS[config.optimizer](config.learning_rate))


def make_scorer_train_step(
  graphdef: nnx.GraphDef, *, optimizer: optax.GradientTransformation, config: ScorerTrainConfig
) -> Callable[[TrainState, dict, Array], tuple[TrainState, dict]]:
  """Builds `train_step(state, batch, vocabulary) -> (state, metrics)`; jit it where it is called.

  The batch is a dict of `images` (B, F, Vw, H, W, 3) uint8, `status` (B, 8), `trajectory`
  (B, 8, 3), `has_trajectory` (B,) bool and `targets`, a dict of `METRICS` -> (B, V). The
  vocabulary is (V, 40, 3) at 10 Hz (an argument, so one compiled step serves any vocabulary of
  that size).
  """

  def train_step(state: TrainState, batch: dict, vocabulary: Array) -> tuple[TrainState, dict]:
    key = jax.random.fold_in(state.rng, state.step)
    keep = vocabulary_dropout(key, vocabulary.shape[0], keep=config.vocab_keep)
    candidates = vocabulary[keep]
    targets = {k: jnp.take(batch["targets"][k], keep, axis=1) for k in METRICS}
    labels = imitation_target(to_2hz(candidates), batch["trajectory"], sigma=config.sigma)

    def loss_fn(params):
      logits = nnx.merge(graphdef, params)(batch["images"], batch["status"], candidates)
      return scorer_loss(
        logits, targets, labels, weights=config.weights, mask=batch["has_trajectory"]
      )

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics, grad_norm=optax.tree_utils.tree_norm(grads))
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

  return train_step


@functools.lru_cache(maxsize=8)
def jit_train_step(graphdef: nnx.GraphDef, *, config: ScorerTrainConfig):
  """`make_scorer_train_step` with `scorer_optimizer(config)` under `jax.jit`, donating the state
  (pass a copy to keep one). Kept per (graphdef, config): a resumed or repeated run in the same
  process reuses the compiled step."""
  return jax.jit(
    make_scorer_train_step(graphdef, optimizer=scorer_optimizer(config), config=config),
    donate_argnums=0,
  )


def make_scorer_eval_step(graphdef: nnx.GraphDef, *, config: ScorerTrainConfig):
  """Builds `eval_step(params, batch, vocabulary) -> metrics` over the whole vocabulary.

  Metrics: the loss terms (no dropout) and `selection_scores` (B, V) (for ranking checks).
  """

  def eval_step(params, batch: dict, vocabulary: Array) -> dict:
    logits = nnx.merge(graphdef, params)(batch["images"], batch["status"], vocabulary)
    labels = imitation_target(to_2hz(vocabulary), batch["trajectory"], sigma=config.sigma)
    _, metrics = scorer_loss(
      logits, batch["targets"], labels, weights=config.weights, mask=batch["has_trajectory"]
    )
    return dict(metrics, selection_scores=selection_score(logits, SelectionWeights()))

  return eval_step


def spearman(a: np.ndarray, b: np.ndarray) -> float:
  """Spearman rank correlation of two (K,) arrays (average ranks for ties); NaN if constant."""

  def ranks(x):
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    # Average ranks of ties.
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=r)
    return sums[inv] / counts[inv]

  ra, rb = ranks(np.asarray(a, np.float64)), ranks(np.asarray(b, np.float64))
  if ra.std() == 0 or rb.std() == 0:
    return float("nan")
  return float(np.corrcoef(ra, rb)[0, 1])


# ---------------------------------------------------------------------------------------------
# Data


class ScorerData:
  """Training scenes: feature-cache entries joined with their targets by token.

  Args:
    cache: a `data.cache.FeatureCache` (its split's tokens).
    store: a `targets.TargetStore` for the vocabulary being trained.
    tokens: only these tokens (default: every cached token that has targets).

  Raises:
    NavsimDataError: no token is in both.
  """

  def __init__(self, cache: Any, store: Any, tokens: Sequence[str] | None = None):
    self.cache = cache
    self.store = store
    wanted = cache.tokens if tokens is None else tokens
    self.tokens = [t for t in wanted if t in cache and t in store]
    if not self.tokens:
      raise NavsimDataError(
        f"no scene is both in feature cache {cache.cache_dir} and in targets "
        f"{store.targets_dir}: build the targets for the cache's split with "
        "`python -m drivefuture_jax.scorer.targets --split NAME --vocab FILE`"
      )

  def __len__(self) -> int:
    return len(self.tokens)

  def batch(self, tokens: Sequence[str]) -> dict:
    """Numpy batch of these tokens (see `make_scorer_train_step` for the keys)."""
    entries = [self.cache[t] for t in tokens]
    shards = [self.store[t] for t in tokens]
    return {
      "images": np.stack([e["images"] for e in entries]),
      "status": np.stack([e["status"] for e in entries]).astype(np.float32),
      "trajectory": np.stack([e["trajectory"][:8] for e in entries]).astype(np.float32),
      "has_trajectory": np.asarray([bool(e["has_trajectory"]) for e in entries]),
      "targets": {k: np.stack([s[k] for s in shards]).astype(np.float32) for k in METRICS},
    }

  def batches(self, batch_size: int, *, seed: int, epoch: int, skip: int = 0) -> Iterator[dict]:
    """The epoch's full batches in an order fixed by (seed, epoch); the remainder is dropped.

    `skip` leaves out the epoch's first batches without reading them (resuming mid-epoch).
    """
    order = np.random.default_rng([seed, epoch]).permutation(len(self.tokens))
    for start in range(skip * batch_size, len(order) - batch_size + 1, batch_size):
      yield self.batch([self.tokens[i] for i in order[start : start + batch_size]])


def to_device(batch: dict) -> dict:
  """Numpy batch -> jax arrays (the one host-to-device transfer of the loop)."""
  return jax.tree.map(jnp.asarray, batch)


def train_scorer(
  model: nnx.Module,
  data: ScorerData,
  vocabulary: np.ndarray,
  config: ScorerTrainConfig,
  *,
  max_steps: int | None = None,
  state: TrainState | None = None,
  progress: bool = False,
  on_log: Callable[[TrainState, dict], None] | None = None,
  on_epoch: Callable[[TrainState, int], None] | None = None,
) -> tuple[TrainState, list[dict]]:
  """Trains the scorer for `config.epochs` epochs (or `max_steps` steps in total).

  A run resumed from a `state` of step s continues with the batch that step s + 1 of an
  uninterrupted run would take (the batch order is fixed by (seed, epoch), the dropout by the
  step), so the result does not depend on where it was interrupted.

  Args:
    model: a `scorer.model.ScorerModel` (its parameters are the starting point).
    data: the training scenes.
    vocabulary: (V, 40, 3) the vocabulary the targets were built for.
    config: training settings.
    max_steps: stop after this many steps in total (counting a resumed state's).
    state: resume from this state instead of the model's parameters.
    progress: progress bar over steps.
    on_log: called with (state, history row) every `log_every` steps and at the end.
    on_epoch: called with (state, epoch) after each full epoch (a checkpoint, say).

  Returns:
    (final state, history of this call: one dict of float metrics, with `step`, every
    `log_every` steps and at the last step).
  """
  if len(data) < config.batch_size:
    raise ValueError(
      f"{len(data)} training scenes cannot fill a batch of {config.batch_size}: lower "
      "scorer.batch_size"
    )
  graphdef, params = nnx.split(model)
  optimizer = scorer_optimizer(config)
  if state is None:
    state = TrainState.create(params, optimizer, seed=config.seed, ema=False)
  step_fn = jit_train_step(graphdef, config=config)
  vocab = jnp.asarray(vocabulary, jnp.float32)
  per_epoch = len(data) // config.batch_size
  total = (
    per_epoch * config.epochs if max_steps is None else min(max_steps, per_epoch * config.epochs)
  )
  done = int(state.step)
  history: list[dict] = []
  bar = progress_bar(
    total=total, desc="scorer training", unit="step", disable=not progress, initial=min(done, total)
  )
  for epoch in range(done // per_epoch, config.epochs):
    if done >= total:
      break
    skip = done - epoch * per_epoch
    for batch in data.batches(config.batch_size, seed=config.seed, epoch=epoch, skip=skip):
      if done >= total:
        break
      state, metrics = step_fn(state, to_device(batch), vocab)
      done += 1
      bar.update(1)
      if done % config.log_every == 0 or done == total:
        row = {k: float(v) for k, v in metrics.items()}
        row["step"] = done
        history.append(row)
        bar.set_postfix(loss=f"{row['loss']:.4f}")
        if on_log is not None:
          on_log(state, row)
    if on_epoch is not None and done == (epoch + 1) * per_epoch:
      on_epoch(state, epoch)
  bar.close()
  return state, history
