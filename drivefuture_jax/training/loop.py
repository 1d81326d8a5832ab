"""The training loop: builds model, optimizer and state on a mesh, resumes from the latest
checkpoint, runs the jitted step over the input pipeline, logs, checkpoints every epoch and on
SIGTERM/SIGINT, and stops on a non-finite loss before anything corrupt is saved.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import pathlib
import signal
import time
from collections.abc import Callable, Iterator
from typing import Protocol

import jax
import numpy as np
from flax import nnx

from drivefuture_jax.data.stats import resolve_stats
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.training.loss import loss_config_from_config
from drivefuture_jax.models.drivefuture import model_from_config
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.training import mesh as mesh_lib
from drivefuture_jax.training.checkpointing import (
  Checkpointer,
  abstract_like,
  check_config_matches,
  save_config_json,
)
from drivefuture_jax.training.logging import MetricLogger
from drivefuture_jax.training.optimizer import make_optimizer
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.training.steps import StepConfig, make_train_step

log = logging.getLogger(__name__)


class TrainData(Protocol):
  """An input iterator over global training batches placed on the mesh.

  `steps_per_epoch` batches make one epoch; `get_state()`/`set_state()` save and restore the
  position so that a resumed run reads the exact next batch.
  """

  steps_per_epoch: int

  def __next__(self) -> dict: ...

  def get_state(self) -> dict: ...

  def set_state(self, state: dict) -> None: ...


class NonFiniteLossError(FloatingPointError):
  """Training produced a NaN/Inf loss; nothing was saved after the last good checkpoint."""


@dataclasses.dataclass
class TrainResult:
  state: TrainState
  step: int
  stopped_by_signal: bool
  workdir: pathlib.Path


def diffusion_schedule_from_config(config) -> DDPMSchedule:
  d = config.diffusion
  return DDPMSchedule(
    num_train_timesteps=d.num_train_timesteps,
    beta_schedule=d.beta_schedule,
    clip_sample=d.clip_sample,
    clip_range=d.clip_range,
  )


@contextlib.contextmanager
def _stop_on_signals():
  """Turns SIGTERM/SIGINT into a flag checked between steps (restores the old handlers)."""
  flag = {"signal": None}

  def handler(signum, frame):
    flag["signal"] = signum

  old = {}
  for sig in (signal.SIGTERM, signal.SIGINT):
    try:
      old[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread
      pass
  try:
    yield flag
  finally:
    for sig, h in old.items():
      signal.signal(sig, h)


def _first_non_finite(pending: list[tuple[int, dict]]) -> tuple[int, str] | None:
  for step, metrics in pending:
    for part in ("plan", "bev", "loss", "grad_norm"):
      if part in metrics and not np.isfinite(np.asarray(metrics[part])):
        return step, part
  return None


def run_training(
  config,
  workdir: str | pathlib.Path,
  make_data: Callable[[jax.sharding.Sharding, int], TrainData],
  *,
  mesh=None,
  progress: bool = True,
  max_steps: int | None = None,
) -> TrainResult:
  """Trains `config` in `workdir`, resuming from its latest checkpoint.

  Args:
    config: the full ConfigDict (model, diffusion, train sections).
    workdir: run directory (checkpoints/, metrics.jsonl, tensorboard/, config.json).
    make_data: `make_data(batch_sharding, global_batch) -> TrainData`; the global batch is
      `train.batch_size` (per device) times the mesh's devices (`mesh.BatchSizes`).
    mesh: device mesh (default: all devices on `data`).
    progress: show a progress bar (`drivefuture_jax.progress`).
    max_steps: stop after this many micro-steps in total (for tests); default epochs x steps.

  Returns:
    TrainResult with the final state.
  """
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  mesh = mesh or mesh_lib.make_mesh()
  check_config_matches(workdir, config)
  t = config.train
  sizes = mesh_lib.batch_sizes(t.batch_size, t.grad_accum, mesh)
  data = make_data(mesh_lib.batch_sharding(mesh), sizes.global_batch)
  steps_per_epoch = data.steps_per_epoch
  total_steps = int(t.epochs * steps_per_epoch)
  if max_steps is not None:
    total_steps = min(total_steps, max_steps)

  model = model_from_config(config.model, seed=config.seed)
  graphdef, params = nnx.split(model)
  optimizer, lr_schedule = make_optimizer(
    learning_rate=t.learning_rate,
    name=t.optimizer,
    grad_clip=t.grad_clip,
    grad_accum=t.grad_accum,
    warmup_steps=t.warmup_steps,
    cosine_decay=t.cosine_decay,
    total_steps=max(1, int(t.epochs * steps_per_epoch) // t.grad_accum),
  )
  replicated = mesh_lib.replicated(mesh)
  state = TrainState.create(params, optimizer, seed=config.seed, ema=t.ema_decay > 0)
  state = jax.device_put(state, replicated)

  checkpointer = Checkpointer(workdir, max_to_keep=t.checkpoint_keep)
  start = checkpointer.latest_step()
  if start is not None:
    state, data_state = checkpointer.restore(abstract_like(state, replicated))
    if data_state:
      data.set_state(data_state)
    log.info("resumed %s at step %d", workdir, start)
  else:
    start = 0
  if jax.process_index() == 0:
    save_config_json(workdir, config)
    info = dataclasses.asdict(sizes) | {
      "global_batch": sizes.global_batch,
      "update_batch": sizes.update_batch,
      "steps_per_epoch": steps_per_epoch,
    }
    (workdir / "batch.json").write_text(json.dumps(info, indent=2) + "\n")
    if progress:
      print(f"{sizes.describe()}; {steps_per_epoch} micro-steps per epoch", flush=True)
  log.info("%s; %d micro-steps per epoch", sizes.describe(), steps_per_epoch)

  train_step = jax.jit(
    make_train_step(
      graphdef,
      optimizer=optimizer,
      lr_schedule=lr_schedule,
      schedule=diffusion_schedule_from_config(config),
      loss_cfg=loss_config_from_config(config),
      step_cfg=StepConfig(
        steps_per_epoch=steps_per_epoch,
        total_epochs=t.epochs,
        latent_align_beta=t.latent_align_beta,
        latent_align_e0=t.latent_align_e0,
        force_alpha_one=t.force_alpha_one,
        ema_decay=t.ema_decay,
        grad_accum=t.grad_accum,
      ),
    ),
    donate_argnums=0,
    out_shardings=(replicated, replicated),
  )

  is_main = jax.process_index() == 0
  logger = MetricLogger(workdir, wandb_project=t.wandb_project, config=config, enabled=is_main)
  bar = progress_bar(
    total=total_steps,
    initial=start,
    disable=not (progress and is_main),
    unit="step",
    desc="train",
  )
  pending: list[tuple[int, dict]] = []
  stopped = False
  step = start
  t_last, n_last = time.perf_counter(), step

  def check_finite():
    bad = _first_non_finite(pending)
    if bad is not None:
      raise NonFiniteLossError(
        f"non-finite {bad[1]} loss at step {bad[0]} in {workdir}; nothing was saved after the last "
        f"checkpoint (step {checkpointer.latest_step()}). Lower train.learning_rate or check the "
        "inputs of that step"
      )

  def save(wait: bool):
    check_finite()
    pending.clear()
    checkpointer.save(step, state, data.get_state(), wait=wait)

  try:
    with _stop_on_signals() as flag:
      while step < total_steps:
        batch = next(data)
        state, metrics = train_step(state, batch)
        step += 1
        pending.append((step, metrics))
        bar.update(1)
        if step % t.log_every == 0 or step == total_steps:
          check_finite()
          now = time.perf_counter()
          last = {k: float(v) for k, v in pending[-1][1].items()}
          last["samples_per_s"] = (step - n_last) * sizes.global_batch / max(now - t_last, 1e-9)
          t_last, n_last = now, step
          logger.write(step, last)
          bar.set_postfix(loss=f"{last['loss']:.3f}", alpha=f"{last['alpha']:.2f}")
          pending.clear()
        epoch_end = step % (steps_per_epoch * t.checkpoint_every_epochs) == 0
        if epoch_end or step == total_steps:
          save(wait=step == total_steps)  # epoch saves run in the background
        if flag["signal"] is not None:
          log.warning("signal %s: saving step %d and stopping", flag["signal"], step)
          if checkpointer.latest_step() != step:
            save(wait=True)
          stopped = True
          break
  finally:
    bar.close()
    logger.close()
    checkpointer.close()
  return TrainResult(state=state, step=step, stopped_by_signal=stopped, workdir=workdir)


class ArrayTrainData:
  """Training batches from in-memory numpy arrays (tests and notebooks).

  Seeded shuffle per epoch, drop-remainder batching, device_put with the batch sharding, and a
  position that can be saved and restored.
  """

  def __init__(self, arrays: dict[str, np.ndarray], sharding, batch_size: int, *, seed: int = 0):
    self.arrays = arrays
    self.sharding = sharding
    self.batch_size = batch_size
    self.seed = seed
    n = len(next(iter(arrays.values())))
    if n < batch_size:
      raise ValueError(f"{n} samples cannot fill one batch of {batch_size}")
    self.n = n
    self.steps_per_epoch = n // batch_size
    self.position = 0

  def _indices(self, position: int) -> np.ndarray:
    epoch, i = divmod(position, self.steps_per_epoch)
    order = np.random.default_rng([self.seed, epoch]).permutation(self.n)
    return order[i * self.batch_size : (i + 1) * self.batch_size]

  def __iter__(self) -> Iterator[dict]:
    return self

  def __next__(self) -> dict:
    idx = self._indices(self.position)
    self.position += 1
    batch = {k: v[idx] for k, v in self.arrays.items()}
    return jax.device_put(batch, self.sharding)

  def get_state(self) -> dict:
    return {"position": self.position}

  def set_state(self, state: dict) -> None:
    self.position = int(state["position"])


def open_feature_cache(config, split: str, *, paths=None, progress: bool = True):
  """The feature cache of `split` for `config`'s feature settings, built first when missing.

  Training reads only the cache ("cache-only", as the paper trains); a missing cache, or one
  missing this split, is built here with a progress bar (resumable if interrupted).
  """
  from drivefuture_jax.data.cache import CacheError, FeatureCache, build_cache, default_cache_dir
  from drivefuture_jax.data.features import FeatureSettings
  from drivefuture_jax.data.navsim import NavsimPaths
  from drivefuture_jax.data.splits import Split, resolve_split

  paths = NavsimPaths.from_env() if paths is None else paths
  settings = FeatureSettings.from_config(config)
  cache_dir = config.data.get("cache_dir") or default_cache_dir(settings, paths)
  # The cache's manifest names builds by the resolved split's name (a YAML path's stem).
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  try:
    return FeatureCache(cache_dir, split=split.name, settings=settings)
  except CacheError:
    pass
  if jax.process_index() == 0:
    print(
      f"feature cache of split {split.name!r} not found in {cache_dir}: building it now "
      f"({config.data.cache_workers} workers)",
      flush=True,
    )
    report = build_cache(
      split, settings, cache_dir, config.data.cache_workers, paths=paths, progress=progress
    )
    print(report.summary(), flush=True)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("feature cache built")
  return FeatureCache(cache_dir, split=split.name, settings=settings)


class _CacheTrainData:
  """The grain pipeline over a feature cache, with the epoch length the loop needs."""

  def __init__(self, cache, config, sharding, global_batch: int):
    from drivefuture_jax.data import pipeline

    self.steps_per_epoch = pipeline.steps_per_epoch(len(cache), global_batch)
    self._it = pipeline.train_iterator(
      cache,
      global_batch_size=global_batch,
      seed=config.seed,
      sharding=sharding,
      num_workers=config.data.num_workers,
      prefetch=config.data.get("prefetch", 2),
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


def train(config, workdir, *, progress: bool = True, max_steps: int | None = None) -> TrainResult:
  """`train.py`: cache-only training of `config` on `config.data.train_split` in `workdir`.

  The trajectory statistics (`data.traj_stats`: the training split's own by default) go into the
  model section of a copy of `config`, and so into the run's config.json and its evaluation.
  """
  mesh_lib.maybe_initialize_distributed()
  config = copy.deepcopy(config)
  cache = open_feature_cache(config, config.data.train_split, progress=progress)
  stats = resolve_stats(config.data.traj_stats, cache, progress=progress)
  with config.unlocked():
    config.model.traj_mean = stats.mean
    config.model.traj_std = stats.std
  if progress and jax.process_index() == 0:
    origin = config.data.traj_stats or f"feature cache of {cache.split}, {stats.num_scenes} scenes"
    print(
      f"trajectory statistics ({origin}): mean {stats.mean[0]:.4f} {stats.mean[1]:.4f}, "
      f"std {stats.std[0]:.4f} {stats.std[1]:.4f} m per step",
      flush=True,
    )
  holder = {}

  def make_data(sharding, global_batch):
    holder["data"] = _CacheTrainData(cache, config, sharding, global_batch)
    return holder["data"]

  try:
    return run_training(config, workdir, make_data, progress=progress, max_steps=max_steps)
  finally:
    if "data" in holder:
      holder["data"].close()
