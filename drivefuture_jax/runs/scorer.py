"""The `scorer` section of a config to the scorer library's typed settings.

The one place that reads `config.scorer.*` (configs/scorer_navtrain.py, configs/scorer_demo.py):

  scorer.model      -> `model_config` (scorer.model.ScorerModelConfig)
  scorer.train      -> `train_config` (scorer.training.ScorerTrainConfig with its LossWeights)
  scorer.selection  -> `selection_weights` (scorer.select.SelectionWeights)
  scorer.candidates -> `candidates` ("proposals" | "proposals+vocab")
  scorer.target_*   -> `target_settings` (scorer.targets.TargetSettings)
  scorer.vocab_*    -> `vocabulary_settings` (VocabularySettings: files, sizes, seed, split)

`scorer_settings` returns all of them as one `ScorerSettings`. Every function refuses keys of
its section that the settings do not know (a typo would otherwise be ignored).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import ml_collections

from drivefuture_jax.scorer.loss import LossWeights
from drivefuture_jax.scorer.model import ScorerModelConfig
from drivefuture_jax.scorer.select import Candidates, SelectionWeights, check_candidates
from drivefuture_jax.scorer.targets import TargetSettings
from drivefuture_jax.scorer.training import ScorerTrainConfig


def _section(config: ml_collections.ConfigDict, path: str) -> ml_collections.ConfigDict:
  node = config
  for name in path.split("."):
    if name not in node:
      raise KeyError(
        f"config has no {path!r} section: load a scorer config (configs/scorer_navtrain.py or "
        "configs/scorer_demo.py)"
      )
    node = node[name]
  return node


def _kwargs(section: Any, cls: type, where: str, skip: tuple[str, ...] = ()) -> dict[str, Any]:
  """Fields of dataclass `cls` present in `section` (lists as tuples); unknown keys raise."""
  fields = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(section.keys()) - fields - set(skip))
  if unknown:
    raise ValueError(f"config {where} has unknown fields {unknown}; known: {sorted(fields)}")
  out = {}
  for name in fields & set(section.keys()):
    value = section[name]
    out[name] = tuple(value) if isinstance(value, list | tuple) else value
  return out


def model_config(config: ml_collections.ConfigDict) -> ScorerModelConfig:
  """`ScorerModelConfig` from `scorer.model`, checked against the feature cache's images."""
  cfg = ScorerModelConfig(
    **_kwargs(_section(config, "scorer.model"), ScorerModelConfig, "scorer.model")
  )
  if "model" in config:
    views, frames = int(config.model.num_views), int(config.model.num_frames)
    if cfg.num_views != views or cfg.num_frames > frames:
      raise ValueError(
        f"scorer.model takes {cfg.num_frames} frames x {cfg.num_views} views, but the feature "
        f"cache (model.num_frames, model.num_views) holds {frames} x {views}"
      )
  return cfg


def train_config(config: ml_collections.ConfigDict) -> ScorerTrainConfig:
  """`ScorerTrainConfig` from `scorer.train` (its `weights` subsection -> `LossWeights`)."""
  section = _section(config, "scorer.train")
  kwargs = _kwargs(section, ScorerTrainConfig, "scorer.train")
  if "weights" in section:
    kwargs["weights"] = LossWeights(**_kwargs(section.weights, LossWeights, "scorer.train.weights"))
  return ScorerTrainConfig(**kwargs)


def selection_weights(config: ml_collections.ConfigDict) -> SelectionWeights:
  """`SelectionWeights` from `scorer.selection`."""
  section = _section(config, "scorer.selection")
  return SelectionWeights(**_kwargs(section, SelectionWeights, "scorer.selection"))


def candidates(config: ml_collections.ConfigDict) -> Candidates:
  """`scorer.candidates`, checked: "proposals" or "proposals+vocab"."""
  value = str(_section(config, "scorer").candidates)
  check_candidates(value)
  return value


def target_settings(config: ml_collections.ConfigDict) -> TargetSettings:
  """`TargetSettings` (NAVSIM v2 scorer defaults) with `scorer.target_chunk`."""
  return TargetSettings(chunk=int(_section(config, "scorer").target_chunk))


@dataclasses.dataclass(frozen=True, kw_only=True)
class VocabularySettings:
  """Where the vocabularies and targets live and how they are built.

  Attributes:
    vocab_file: the training vocabulary (.npz), None to build one.
    vocab_size: its size V.
    inference_vocab_file: the vocabulary scored with the proposals at inference, or None.
    inference_vocab_size: its size.
    vocab_seed: k-means seed.
    vocab_split: the split whose human trajectories are clustered.
    targets_dir: the targets folder, None for `targets.default_targets_dir`.
    target_workers: processes scoring scenes.
  """

  vocab_file: Path | None
  vocab_size: int
  inference_vocab_file: Path | None
  inference_vocab_size: int
  vocab_seed: int
  vocab_split: str
  targets_dir: Path | None
  target_workers: int

  def __post_init__(self):
    if self.vocab_size < 1 or self.inference_vocab_size < 0:
      raise ValueError(
        f"scorer.vocab_size must be >= 1 and inference_vocab_size >= 0, got {self.vocab_size}, "
        f"{self.inference_vocab_size}"
      )


def vocabulary_settings(config: ml_collections.ConfigDict) -> VocabularySettings:
  """`VocabularySettings` from the `scorer.vocab_*` and `scorer.target*` fields."""
  s = _section(config, "scorer")
  path = lambda v: Path(v) if str(v or "") else None
  return VocabularySettings(
    vocab_file=path(s.vocab_file),
    vocab_size=int(s.vocab_size),
    inference_vocab_file=path(s.inference_vocab_file),
    inference_vocab_size=int(s.inference_vocab_size),
    vocab_seed=int(s.vocab_seed),
    vocab_split=str(s.vocab_split),
    targets_dir=path(s.targets_dir),
    target_workers=int(s.target_workers),
  )


@dataclasses.dataclass(frozen=True)
class ScorerSettings:
  """Everything `config.scorer` says, typed."""

  model: ScorerModelConfig
  train: ScorerTrainConfig
  selection: SelectionWeights
  candidates: str
  targets: TargetSettings
  vocabulary: VocabularySettings


SCORER_KEYS = frozenset(
  {
    "model",
    "train",
    "selection",
    "candidates",
    "target_chunk",
    "target_workers",
    "targets_dir",
    "vocab_file",
    "vocab_size",
    "inference_vocab_file",
    "inference_vocab_size",
    "vocab_seed",
    "vocab_split",
  }
)


def scorer_settings(config: ml_collections.ConfigDict) -> ScorerSettings:
  """All of `config.scorer` as typed settings.

  Raises:
    KeyError: the config has no scorer section.
    ValueError: a field is unknown or out of range.
  """
  unknown = sorted(set(_section(config, "scorer").keys()) - SCORER_KEYS)
  if unknown:
    raise ValueError(f"config scorer has unknown fields {unknown}; known: {sorted(SCORER_KEYS)}")
  return ScorerSettings(
    model=model_config(config),
    train=train_config(config),
    selection=selection_weights(config),
    candidates=candidates(config),
    targets=target_settings(config),
    vocabulary=vocabulary_settings(config),
  )
