"""Trained runs: finding a checkpoint, restoring a model from it, and warm-starting from one.

`load_trained_model` restores what evaluate.py and the notebook sample from. `warm_start_params`
is `train.init_from`: a run's parameters copied into a new model wherever the paths and shapes
match (a planner trained with `model.use_wm=False` into the full model: the new future
cross-attention starts at zero, so the warm-started model plans as the old one did).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import pathlib

import ml_collections
from flax import nnx

from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_run_config
from drivefuture_jax.training.checkpointing import CheckpointError, check_config_matches
from drivefuture_jax.training.loop import restore_params
from drivefuture_jax.training.warm_start import WarmStartReport, merge_params


@dataclasses.dataclass(frozen=True)
class LoadedModel:
  graphdef: nnx.GraphDef
  params: nnx.State
  config: ml_collections.ConfigDict
  workdir: pathlib.Path
  step: int


def resolve_checkpoint(workdir=None, checkpoint=None) -> tuple[pathlib.Path, int | None]:
  """(workdir, step) from `--workdir DIR` (latest step) or `--checkpoint DIR/checkpoints/STEP`."""
  if checkpoint is not None:
    path = pathlib.Path(checkpoint)
    if not path.is_dir() or not path.name.isdigit() or path.parent.name != "checkpoints":
      raise CheckpointError(
        f"--checkpoint {path} is not a checkpoint folder <workdir>/checkpoints/<step>"
      )
    return path.parent.parent, int(path.name)
  if workdir is None:
    raise CheckpointError("give --workdir (a training run) or --checkpoint, or --baseline NAME")
  path = pathlib.Path(workdir)
  if not path.is_dir():
    raise CheckpointError(
      f"workdir {path} does not exist; train first: python train.py "
      f"--config configs/demo.py --workdir {path}"
    )
  return path, None


def load_trained_model(
  workdir=None, checkpoint=None, config=None, *, use_ema: bool = True
) -> LoadedModel:
  """Restores a trained model.

  Args:
    workdir: a training run (its latest checkpoint), or
    checkpoint: `<workdir>/checkpoints/<step>`.
    config: the run's config; default its saved config.json. A config whose model or diffusion
      section differs from the run's is refused, except for the trajectory statistics: those
      are the run's (training computed them), whatever `config` says.
    use_ema: take the EMA parameters when the run kept them.
  """
  run, step = resolve_checkpoint(workdir, checkpoint)
  saved = load_run_config(run)
  if config is None:
    config = saved
  else:
    config = copy.deepcopy(config)
    config.model.traj_mean = tuple(saved.model.traj_mean)
    config.model.traj_std = tuple(saved.model.traj_std)
    check_config_matches(run, build.record(config))
  graphdef, abstract_params = build.abstract_model(config)
  params, step = restore_params(
    run, abstract_params, build.train_settings(config), step=step, use_ema=use_ema
  )
  return LoadedModel(graphdef, params, config, run, int(step))


def has_checkpoint(workdir: str | pathlib.Path) -> bool:
  """Whether `workdir` holds at least one checkpoint (`checkpoints/<step>`)."""
  ckpt = pathlib.Path(workdir) / "checkpoints"
  return ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())


def warm_start_params(
  params: nnx.State, source: str | pathlib.Path, *, use_ema: bool = True
) -> tuple[nnx.State, WarmStartReport]:
  """`params` with every array that a trained run also has (same path and shape) taken from it.

  Args:
    params: the new model's initialised parameters.
    source: a training run (its latest checkpoint) or `<run>/checkpoints/<step>`.
    use_ema: take the source's EMA parameters when it kept them (what its evaluation used).

  Returns:
    (params, report): the report lists the copied, new and unused arrays.
  """
  path = pathlib.Path(source)
  if path.parent.name == "checkpoints" and path.name.isdigit():
    loaded = load_trained_model(checkpoint=path, use_ema=use_ema)
  else:
    loaded = load_trained_model(workdir=path, use_ema=use_ema)
  merged, report = merge_params(params, loaded.params)
  report = dataclasses.replace(report, source=f"{loaded.workdir} step {loaded.step}")
  return merged, report


def write_warm_start_report(workdir: pathlib.Path, report: WarmStartReport) -> pathlib.Path:
  """`<workdir>/warm_start.json`: every copied, new and unused array with its shape."""
  path = pathlib.Path(workdir) / "warm_start.json"
  path.write_text(json.dumps(report.to_dict(), indent=2) + "\n")
  return path
