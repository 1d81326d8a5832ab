"""`train.py`: cache-only training of a config on its training split.

Builds the feature cache when missing, resolves the trajectory statistics (`data.traj_stats`),
builds the model, objective, schedule and loop settings from the config (`runs.build`) and runs
`training.loop.run_training` over the grain pipeline of the cache.
"""

from __future__ import annotations

import copy
import json
import os
import pathlib

import jax
import ml_collections
from flax import nnx

from drivefuture_jax.data import pipeline
from drivefuture_jax.data.cache import FeatureCache
from drivefuture_jax.data.stats import resolve_stats
from drivefuture_jax.models.pretrained import load_backbone_weights
from drivefuture_jax.runs import build
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.restore import (
  has_checkpoint,
  warm_start_params,
  write_warm_start_report,
)
from drivefuture_jax.training import mesh as mesh_lib
from drivefuture_jax.training.loop import TrainResult, run_training


class CacheTrainData:
  """The grain pipeline over a feature cache, with the epoch length the loop needs."""

  def __init__(
    self,
    cache: FeatureCache,
    sharding,
    global_batch: int,
    *,
    seed: int,
    num_workers: int,
    prefetch: int,
  ):
    self.steps_per_epoch = pipeline.steps_per_epoch(len(cache), global_batch)
    self._it = pipeline.train_iterator(
      cache,
      global_batch_size=global_batch,
      seed=seed,
      sharding=sharding,
      num_workers=num_workers,
      prefetch=prefetch,
    )

  def __next__(self) -> dict:
    batch = dict(next(self._it))
    batch.pop("token", None)
    return batch

  def get_state(self) -> dict:
    return self._it.get_state()

  def set_state(self, state: dict) -> None:
    self._it.set_state(state)

  def close(self) -> None:
    self._it.close()


def validation_batches(cache: FeatureCache, *, max_tokens: int):
  """`val_data` for the loop: full batches of the first `max_tokens` tokens of `cache`.

  Each call is a new pass over the same batches (the eval pipeline's fixed order); a last
  partial batch is left out, so every batch weighs the same in the mean.
  """

  def batches(sharding, global_batch: int):
    it = pipeline.eval_iterator(cache, global_batch_size=global_batch, sharding=sharding)
    try:
      seen = 0
      for batch in it:
        if seen + global_batch > max_tokens or not bool(jax.device_get(batch["valid"]).all()):
          break
        seen += global_batch
        batch = dict(batch)
        batch.pop("token", None)
        batch.pop("valid", None)
        yield batch
    finally:
      it.close()

  return batches


def with_trajectory_stats(
  config: ml_collections.ConfigDict, cache: FeatureCache, *, progress: bool = True
) -> ml_collections.ConfigDict:
  """A copy of `config` whose `model.traj_mean`/`traj_std` are `data.traj_stats`' statistics.

  `data.traj_stats`: "" the training split's own (computed from `cache`), "navtrain" the
  published navtrain ones, or a `python -m drivefuture_jax.data.stats` file.
  """
  stats = resolve_stats(config.data.traj_stats, cache, progress=progress)
  config = copy.deepcopy(config)
  config.model.traj_mean = stats.mean
  config.model.traj_std = stats.std
  if progress and jax.process_index() == 0:
    origin = config.data.traj_stats or f"feature cache of {cache.split}, {stats.num_scenes} scenes"
    print(
      f"trajectory statistics ({origin}): mean {stats.mean[0]:.4f} {stats.mean[1]:.4f}, "
      f"std {stats.std[0]:.4f} {stats.std[1]:.4f} m per step",
      flush=True,
    )
  return config


def train_on(
  config: ml_collections.ConfigDict,
  workdir: str | os.PathLike,
  make_data,
  *,
  mesh=None,
  progress: bool = True,
  max_steps: int | None = None,
) -> TrainResult:
  """Trains `config` in `workdir` on any data: `make_data(sharding, global_batch) -> TrainData`.

  `config.model` is used as it is (its trajectory statistics included); `train` is this over
  the feature cache, with the statistics resolved first. With `train.val_split`, the loss parts
  on its first `train.val_max_tokens` tokens are logged every `train.val_every_epochs` epochs
  (split "val" in metrics.jsonl and TensorBoard). A new run with `train.init_from` starts
  from that run's parameters where they match (`runs.restore.warm_start_params`), with a fresh
  optimizer; the table of copied and new arrays is printed and kept in warm_start.json.
  `model.backbone_weights` loads a pretrained trunk into the new model first (its table is
  printed and kept in backbone_weights.json).
  """
  workdir = pathlib.Path(workdir)
  val_data = None
  if config.train.val_split:
    val_cache = open_feature_cache(config, config.train.val_split, progress=progress)
    val_data = validation_batches(val_cache, max_tokens=int(config.train.val_max_tokens))

  def init_model():
    model = build.build_model(config)
    if has_checkpoint(workdir):
      return model
    weights = build.backbone_weights(config)
    if weights is not None:  # pretrained trunk: after init, before a warm start
      loaded = load_backbone_weights(model.encoder.backbone, weights[0], weights[1])
      if jax.process_index() == 0:
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "backbone_weights.json").write_text(json.dumps(loaded.to_dict(), indent=2))
        print(loaded.table(), flush=True)
    if not config.train.init_from:
      return model
    graphdef, params = nnx.split(model)
    params, report = warm_start_params(params, config.train.init_from)
    if jax.process_index() == 0:
      workdir.mkdir(parents=True, exist_ok=True)
      write_warm_start_report(workdir, report)
      if progress:
        print(report.table(), flush=True)
    return nnx.merge(graphdef, params)

  return run_training(
    workdir,
    make_data,
    init_model=init_model,
    settings=build.train_settings(config),
    schedule=build.diffusion_schedule(config),
    loss=build.loss_config(config),
    record=build.record(config),
    val_data=val_data,
    mesh=mesh,
    progress=progress,
    max_steps=max_steps,
  )


def train(
  config: ml_collections.ConfigDict,
  workdir: str | os.PathLike,
  *,
  progress: bool = True,
  max_steps: int | None = None,
) -> TrainResult:
  """Trains `config` on `config.data.train_split` in `workdir` (resuming when it has a run).

  The trajectory statistics go into the model section of a copy of `config`, and so into the
  run's config.json and its evaluation; the caller's config is not changed.
  """
  mesh_lib.maybe_initialize_distributed()
  cache = open_feature_cache(config, config.data.train_split, progress=progress)
  config = with_trajectory_stats(config, cache, progress=progress)
  holder = {}

  def make_data(sharding, global_batch):
    holder["data"] = CacheTrainData(
      cache,
      sharding,
      global_batch,
      seed=config.seed,
      num_workers=config.data.num_workers,
      prefetch=config.data.prefetch,
    )
    return holder["data"]

  try:
    return train_on(config, workdir, make_data, progress=progress, max_steps=max_steps)
  finally:
    if "data" in holder:
      holder["data"].close()
