"""Metric logging: JSONL, TensorBoard event files (tensorboardX), optional Weights & Biases."""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Mapping

import numpy as np


class MetricLogger:
  """Writes scalar metrics per step to `<workdir>/metrics.jsonl` and TensorBoard events."""

  def __init__(
    self,
    workdir: str | pathlib.Path,
    *,
    tensorboard: bool = True,
    wandb_project: str = "",
    config: Mapping | None = None,
    enabled: bool = True,
  ):
    self.enabled = enabled
    self.workdir = pathlib.Path(workdir)
    self._tb = None
    self._wandb = None
    if not enabled:
      return
    self.workdir.mkdir(parents=True, exist_ok=True)
    self._jsonl = open(self.workdir / "metrics.jsonl", "a")  # noqa: SIM115 - closed in close()
    if tensorboard:
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(str(self.workdir / "tensorboard"))
    if wandb_project:
      try:
        import wandb
      except ImportError as e:
        raise ImportError(
          "W&B logging needs `pip install wandb`; or leave train.wandb_project empty"
        ) from e
      self._wandb = wandb.init(
        project=wandb_project,
        dir=str(self.workdir),
        config=dict(config) if config is not None else None,
      )

  def write(self, step: int, metrics: dict, *, split: str = "train") -> None:
    """One record of scalars at `step`; `split` tells training ("train") from validation ("val").

    metrics.jsonl gets `{"step", "time", "split", **metrics}`, TensorBoard `<split>/<name>`,
    W&B the names as they are for training and `<split>/<name>` otherwise.
    """
    if not self.enabled:
      return
    scalars = {k: float(np.asarray(v)) for k, v in metrics.items()}
    record = {"step": int(step), "time": time.time(), "split": split, **scalars}
    self._jsonl.write(json.dumps(record) + "\n")
    self._jsonl.flush()
    if self._tb is not None:
      for k, v in scalars.items():
        self._tb.add_scalar(f"{split}/{k}", v, step)
    if self._wandb is not None:
      named = scalars if split == "train" else {f"{split}/{k}": v for k, v in scalars.items()}
      self._wandb.log(named, step=step)

  def close(self) -> None:
    if not self.enabled:
      return
    self._jsonl.close()
    if self._tb is not None:
      self._tb.close()
    if self._wandb is not None:
      self._wandb.finish()


def read_metrics(workdir: str | pathlib.Path, split: str = "train") -> list[dict]:
  """The JSONL records of one split ("train" or "val") of a workdir, in order."""
  path = pathlib.Path(workdir) / "metrics.jsonl"
  if not path.exists():
    return []
  records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
  return [r for r in records if r.get("split", "train") == split]
