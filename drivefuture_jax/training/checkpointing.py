"""Checkpoints with orbax: the train state pytree plus the input iterator's state.

All orbax calls live here. A checkpoint is restored against an abstract target (shapes, dtypes
and shardings from `jax.eval_shape`), so it lands directly on the mesh.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping

import jax
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
  """A checkpoint is missing or does not match the configured model."""


class Checkpointer:
  """Saves and restores (TrainState, data-iterator state) under `<workdir>/checkpoints`."""

  def __init__(self, workdir: str | pathlib.Path, *, max_to_keep: int = 3):
    self.directory = pathlib.Path(workdir).resolve() / "checkpoints"
    self.manager = ocp.CheckpointManager(
      self.directory,
      options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
    )

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, data_state: dict | None = None, *, wait: bool = True) -> None:
    """Saves at `step`. `data_state` is the JSON-able state of the input iterator."""
    self.manager.save(
      step,
      args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        data=ocp.args.JsonSave(data_state or {}),
      ),
      force=True,
    )
    if wait:
      self.manager.wait_until_finished()

  def restore(self, abstract_state, step: int | None = None):
    """Restores (state, data_state) at `step` (default: the latest)."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(
        f"no checkpoint under {self.directory}; train first or pass a workdir that holds one"
      )
    try:
      out = self.manager.restore(
        step,
        args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract_state),
          data=ocp.args.JsonRestore(),
        ),
      )
    except (ValueError, KeyError, TypeError) as e:
      raise CheckpointError(
        f"checkpoint {self.directory / str(step)} does not match the configured model ({e}); "
        "use the config the run was trained with (saved as config.json in its workdir)"
      ) from e
    return out.state, dict(out.data or {})

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def abstract_like(tree, shardings=None):
  """ShapeDtypeStructs of a pytree, optionally with shardings (a matching pytree or one)."""
  if shardings is None:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
  if not isinstance(shardings, jax.sharding.Sharding):
    return jax.tree.map(
      lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
    )
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=shardings), tree)


def save_config_json(workdir: pathlib.Path, record: Mapping) -> pathlib.Path:
  """Writes a run's configuration (JSON-ready data) to `<workdir>/config.json`."""
  path = pathlib.Path(workdir) / "config.json"
  path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
  return path


def check_config_matches(
  workdir: pathlib.Path, record: Mapping, sections=("model", "diffusion")
) -> None:
  """Refuses to resume or evaluate a workdir trained with another model or diffusion config.

  Args:
    workdir: the run's folder; nothing is checked when it has no config.json yet.
    record: the configuration (JSON-ready data) to compare with the saved one.
    sections: the top-level sections that must be equal.
  """
  path = pathlib.Path(workdir) / "config.json"
  if not path.exists():
    return
  saved = json.loads(path.read_text())
  current = json.loads(json.dumps(record, sort_keys=True))
  for section in sections:
    a, b = saved.get(section, {}), current.get(section, {})
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
      details = ", ".join(f"{section}.{k}: saved {a.get(k)!r} vs now {b.get(k)!r}" for k in diff)
      raise CheckpointError(
        f"the config differs from the one {workdir} was trained with ({details}); pass "
        f"--config {path} or a new --workdir"
      )
