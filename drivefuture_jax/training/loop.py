"""The training loop: builds optimizer and state on a mesh, resumes from the latest checkpoint,
runs the jitted step over any `TrainData`, logs, checkpoints every epoch and on SIGTERM/SIGINT,
and stops on a non-finite loss before anything corrupt is saved.

It takes typed settings (`TrainSettings`, `LossConfig`, `DDPMSchedule`) and a model factory;
`drivefuture_jax.runs.training` builds them from a config and wires the feature-cache pipeline.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import pathlib
import signal
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Protocol

import jax
import numpy as np
from flax import nnx

from drivefuture_jax import paper
from drivefuture_jax.diffusion.schedules import DDPMSchedule
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.training import mesh as mesh_lib
from drivefuture_jax.training.checkpointing import (
  Checkpointer,
  abstract_like,
  check_config_matches,
  save_config_json,
)
from drivefuture_jax.training.logging import MetricLogger
from drivefuture_jax.training.loss import LossConfig
from drivefuture_jax.training.optimizer import OptimizerSettings, make_optimizer
from drivefuture_jax.training.state import TrainState
from drivefuture_jax.training.steps import StepConfig, make_eval_step, make_train_step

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


VALIDATION_METRICS = ("loss", "plan", "bev", "future")
"""The loss parts a validation averages over its batches."""


class NonFiniteLossError(FloatingPointError):
  """Training produced a NaN/Inf loss; nothing was saved after the last good checkpoint."""


@dataclasses.dataclass
class TrainResult:
  state: TrainState
  step: int
  stopped_by_signal: bool
  workdir: pathlib.Path


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainSettings:
  """How a run trains (everything of the loop but the model, the objective and the data).

  Attributes:
    epochs: E, passes over the training split (fractions allowed).
    batch_size: samples per device per micro-step (the global batch is this times the devices).
    optimizer: optimizer and gradient accumulation.
    latent_align_beta, latent_align_e0: LatentAlign alpha(e) = 1 - sigmoid(beta (e - e0 E)).
    force_alpha_one: ablation switch: alpha = 1 throughout.
    ema_decay: EMA of the parameters per optimizer update; 0 disables it.
    seed: initialisation, noise and data order.
    log_every: micro-steps between metric lines.
    checkpoint_every_epochs: epochs between checkpoints (and one at the end).
    checkpoint_keep: checkpoints kept.
    wandb_project: a Weights & Biases project to log to as well ("" = none).
    val_every_epochs: epochs between validations (and one at the end) when the loop is given
      validation data; 0 validates only at the end.
  """

  epochs: float
  batch_size: int
  optimizer: OptimizerSettings = dataclasses.field(default_factory=OptimizerSettings)
  latent_align_beta: float = paper.LATENT_ALIGN_BETA
  latent_align_e0: float = paper.LATENT_ALIGN_E0
  force_alpha_one: bool = False
  ema_decay: float = 0.0
  seed: int = 0
  log_every: int = 50
  checkpoint_every_epochs: int = 1
  checkpoint_keep: int = 3
  wandb_project: str = ""
  val_every_epochs: int = 0

  def __post_init__(self):
    if not self.epochs > 0:
      raise ValueError(f"train.epochs must be > 0, got {self.epochs}")
    for name in ("batch_size", "log_every", "checkpoint_every_epochs", "checkpoint_keep"):
      if getattr(self, name) < 1:
        raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
    if not 0.0 <= self.ema_decay < 1.0:
      raise ValueError(f"train.ema_decay must be in [0, 1), got {self.ema_decay}")
    if self.val_every_epochs < 0:
      raise ValueError(f"train.val_every_epochs must be >= 0, got {self.val_every_epochs}")

  def step_config(self, steps_per_epoch: int) -> StepConfig:
    """The train step's settings for an epoch of `steps_per_epoch` micro-steps."""
    return StepConfig(
      steps_per_epoch=steps_per_epoch,
      total_epochs=self.epochs,
      latent_align_beta=self.latent_align_beta,
      latent_align_e0=self.latent_align_e0,
      force_alpha_one=self.force_alpha_one,
      ema_decay=self.ema_decay,
      grad_accum=self.optimizer.grad_accum,
    )

  def make_optimizer(self, steps_per_epoch: int = 1):
    """(optimizer, learning-rate schedule) for a run of `epochs` x `steps_per_epoch` steps."""
    total_updates = max(1, int(self.epochs * steps_per_epoch) // self.optimizer.grad_accum)
    return make_optimizer(self.optimizer, total_updates=total_updates)


def restore_params(
  workdir: str | pathlib.Path,
  abstract_params: nnx.State,
  settings: TrainSettings,
  *,
  step: int | None = None,
  use_ema: bool = True,
  mesh=None,
) -> tuple[nnx.State, int]:
  """The parameters of a run's checkpoint (its EMA when kept and `use_ema`).

  Args:
    workdir: the run's folder (checkpoints/ inside).
    abstract_params: shapes and dtypes of the parameters (`nnx.split(nnx.eval_shape(...))[1]`).
    settings: the run's training settings (they fix the optimizer state's structure).
    step: the checkpoint; default the latest.
    use_ema: take the EMA parameters when the run kept them.
    mesh: where to place them (default all devices, replicated).

  Returns:
    (params, step).
  """
  optimizer, _ = settings.make_optimizer()
  abstract_state = jax.eval_shape(
    lambda p: TrainState.create(p, optimizer, seed=0, ema=settings.ema_decay > 0), abstract_params
  )
  mesh = mesh or mesh_lib.make_mesh()
  checkpointer = Checkpointer(workdir)
  try:
    step = checkpointer.latest_step() if step is None else step
    state, _ = checkpointer.restore(abstract_like(abstract_state, mesh_lib.replicated(mesh)), step)
  finally:
    checkpointer.close()
  params = state.ema_params if (use_ema and state.ema_params) else state.params
  return params, int(step)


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


@functools.lru_cache(maxsize=8)
def _compiled_steps(
  graphdef: nnx.GraphDef,
  settings: TrainSettings,
  steps_per_epoch: int,
  schedule: DDPMSchedule,
  loss: LossConfig,
  replicated: jax.sharding.Sharding,
):
  """(optimizer, jitted train step, jitted eval step) of a run's static settings.

  Kept per process: a second run of the same model and settings (a resume, another workdir,
  the next row of a sweep) calls the programs the first one traced and compiled.
  """
  optimizer, lr_schedule = settings.make_optimizer(steps_per_epoch)
  step_cfg = settings.step_config(steps_per_epoch)
  train_step = jax.jit(
    make_train_step(
      graphdef,
      optimizer=optimizer,
      lr_schedule=lr_schedule,
      schedule=schedule,
      loss_cfg=loss,
      step_cfg=step_cfg,
    ),
    donate_argnums=0,
    out_shardings=(replicated, replicated),
  )
  eval_step = jax.jit(make_eval_step(graphdef, schedule=schedule, loss_cfg=loss, step_cfg=step_cfg))
  return optimizer, train_step, eval_step


def run_training(
  workdir: str | pathlib.Path,
  make_data: Callable[[jax.sharding.Sharding, int], TrainData],
  *,
  init_model: Callable[[], nnx.Module],
  settings: TrainSettings,
  schedule: DDPMSchedule,
  loss: LossConfig,
  record: Mapping,
  val_data: Callable[[jax.sharding.Sharding, int], Iterable[dict]] | None = None,
  mesh=None,
  progress: bool = True,
  max_steps: int | None = None,
) -> TrainResult:
  """Trains in `workdir`, resuming from its latest checkpoint.

  Args:
    workdir: run directory (checkpoints/, metrics.jsonl, tensorboard/, config.json).
    make_data: `make_data(batch_sharding, global_batch) -> TrainData`; the global batch is
      `settings.batch_size` (per device) times the mesh's devices (`mesh.BatchSizes`).
    init_model: builds the initial model (called once, when no checkpoint exists or to get the
      structure a checkpoint restores into).
    settings: epochs, batch, optimizer, LatentAlign, EMA, logging and checkpointing.
    schedule: the DDPM noise schedule.
    loss: the objective's settings.
    record: the run's full configuration as JSON-ready data: written to config.json, and a
      workdir trained with another model or diffusion section is refused.
    val_data: `val_data(batch_sharding, global_batch)` -> a fresh pass over validation batches
      (the same ones every time); their loss parts, with the EMA parameters when kept, are
      logged as split "val" every `settings.val_every_epochs` epochs and at the end.
    mesh: device mesh (default: all devices on `data`).
    progress: show a progress bar (`drivefuture_jax.progress`).
    max_steps: stop after this many micro-steps in total (for tests); default epochs x steps.

  Returns:
    TrainResult with the final state.
  """
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  mesh = mesh or mesh_lib.make_mesh()
  check_config_matches(workdir, record)
  t = settings
  sizes = mesh_lib.batch_sizes(t.batch_size, t.optimizer.grad_accum, mesh)
  data = make_data(mesh_lib.batch_sharding(mesh), sizes.global_batch)
  steps_per_epoch = data.steps_per_epoch
  total_steps = int(t.epochs * steps_per_epoch)
  if max_steps is not None:
    total_steps = min(total_steps, max_steps)

  graphdef, params = nnx.split(init_model())
  replicated = mesh_lib.replicated(mesh)
  optimizer, train_step, eval_step = _compiled_steps(
    graphdef, t, steps_per_epoch, schedule, loss, replicated
  )
  if val_data is None:
    eval_step = None
  state = TrainState.create(params, optimizer, seed=t.seed, ema=t.ema_decay > 0)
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
    save_config_json(workdir, record)
    info = dataclasses.asdict(sizes) | {
      "global_batch": sizes.global_batch,
      "update_batch": sizes.update_batch,
      "steps_per_epoch": steps_per_epoch,
    }
    (workdir / "batch.json").write_text(json.dumps(info, indent=2) + "\n")
    if progress:
      print(f"{sizes.describe()}; {steps_per_epoch} micro-steps per epoch", flush=True)
  log.info("%s; %d micro-steps per epoch", sizes.describe(), steps_per_epoch)

  val_key = jax.random.key(t.seed + 1)

  def validate() -> dict[str, float]:
    params = state.ema_params if state.ema_params else state.params
    sums: dict[str, float] = {}
    batches = 0
    for i, batch in enumerate(val_data(mesh_lib.batch_sharding(mesh), sizes.global_batch)):
      metrics = eval_step(params, batch, jax.random.fold_in(val_key, i), step)
      for k in VALIDATION_METRICS:
        if k in metrics:
          sums[k] = sums.get(k, 0.0) + float(metrics[k])
      batches += 1
    if not batches:
      raise ValueError(
        f"the validation data gave no full batch of {sizes.global_batch}; use a larger "
        "validation split or a smaller train.batch_size"
      )
    return {k: v / batches for k, v in sums.items()} | {"batches": batches}

  is_main = jax.process_index() == 0
  logger = MetricLogger(workdir, wandb_project=t.wandb_project, config=record, enabled=is_main)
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
        if eval_step is not None and (
          step == total_steps
          or (t.val_every_epochs and step % (steps_per_epoch * t.val_every_epochs) == 0)
        ):
          val = validate()
          logger.write(step, val, split="val")
          if progress and is_main:
            bar.write(
              f"validation at step {step}: "
              + ", ".join(f"{k} {v:.4f}" for k, v in val.items() if k != "batches")
            )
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
