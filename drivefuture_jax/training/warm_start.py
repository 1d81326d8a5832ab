"""Warm start: a trained model's parameters copied into a new one wherever path and shape match.

The paper warm-starts the future-conditioned planner from one trained without future conditioning
(Sec. 3.3): the DiT's future cross-attention has a zero-initialised output projection, so with
every other array copied the new model's plans equal the old model's until training moves it.
Arrays only the new model has keep their initialisation; arrays only the source has are unused.
A path present in both with another shape or dtype is an error: the two are different models.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from flax import nnx, traverse_util


@dataclasses.dataclass(frozen=True)
class WarmStartReport:
  """What a warm start did: dotted parameter paths with their shapes.

  Attributes:
    copied: arrays taken from the source.
    new: arrays only the new model has (initialised as the model initialises them).
    unused: arrays only the source has.
    source: where the parameters came from, in words.
  """

  copied: dict[str, tuple[int, ...]]
  new: dict[str, tuple[int, ...]]
  unused: dict[str, tuple[int, ...]]
  source: str = ""

  def to_dict(self) -> dict[str, Any]:
    return {
      "source": self.source,
      **{k: {p: list(s) for p, s in getattr(self, k).items()} for k in ("copied", "new", "unused")},
    }

  def table(self, depth: int = 2) -> str:
    """Markdown table of parameter counts per module (paths cut to `depth` parts)."""
    rows: dict[str, dict[str, int]] = {}
    for kind in ("copied", "new", "unused"):
      for path, shape in getattr(self, kind).items():
        module = ".".join(path.split(".")[:depth])
        rows.setdefault(module, {"copied": 0, "new": 0, "unused": 0})[kind] += int(
          np.prod(shape, dtype=np.int64)
        )
    lines = [
      f"warm start from {self.source}" if self.source else "warm start",
      "",
      "| module | copied | new | unused |",
      "|---|---|---|---|",
    ]
    for module, counts in sorted(rows.items()):
      cells = " | ".join(
        f"{counts[k]:,}" if counts[k] else "-" for k in ("copied", "new", "unused")
      )
      lines.append(f"| {module} | {cells} |")
    total = {k: sum(r[k] for r in rows.values()) for k in ("copied", "new", "unused")}
    lines.append(f"| total | {total['copied']:,} | {total['new']:,} | {total['unused']:,} |")
    return "\n".join(lines)


def _pure(state: nnx.State) -> dict:
  # nnx.to_pure_dict is the newer spelling of State.to_pure_dict (deprecated there).
  return nnx.to_pure_dict(state) if hasattr(nnx, "to_pure_dict") else state.to_pure_dict()


def _flat(state: nnx.State) -> dict[str, Any]:
  pure = _pure(state)
  return {".".join(map(str, k)): v for k, v in traverse_util.flatten_dict(pure).items()}


def merge_params(target: nnx.State, source: nnx.State) -> tuple[nnx.State, WarmStartReport]:
  """`target` with the arrays of `source` at the paths both have.

  Args:
    target: the new model's parameters (initialised).
    source: the trained model's parameters.

  Returns:
    (merged parameters, report).

  Raises:
    ValueError: a shared path whose shape or dtype differs (names the path and both shapes).
  """
  tgt, src = _flat(target), _flat(source)
  copied, new = {}, {}
  mismatched = []
  for path, value in tgt.items():
    if path not in src:
      new[path] = tuple(np.shape(value))
      continue
    other = src[path]
    if np.shape(other) != np.shape(value) or np.dtype(other.dtype) != np.dtype(value.dtype):
      mismatched.append(
        f"{path}: source {tuple(np.shape(other))} {other.dtype}, "
        f"new {tuple(np.shape(value))} {value.dtype}"
      )
      continue
    copied[path] = tuple(np.shape(value))
  if mismatched:
    raise ValueError(
      "the warm-start source is another model (widths or sizes differ): "
      + "; ".join(mismatched[:5])
      + ("; ..." if len(mismatched) > 5 else "")
      + ". Warm-start from a run of the same model.* sizes"
    )
  unused = {p: tuple(np.shape(v)) for p, v in src.items() if p not in tgt}
  flat = traverse_util.flatten_dict(_pure(target))
  for key in flat:
    path = ".".join(map(str, key))
    if path in copied:
      flat[key] = jax.device_put(src[path], getattr(flat[key], "sharding", None))
  merged = jax.tree.map(lambda x: x, target)
  nnx.replace_by_pure_dict(merged, traverse_util.unflatten_dict(flat))
  return merged, WarmStartReport(copied=copied, new=new, unused=unused)
