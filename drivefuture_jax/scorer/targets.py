"""The scorer's training targets: PDM sub-scores of every vocabulary entry in every scene.

GTRS trains on the NAVSIM v2 sub-scores of each vocabulary trajectory in each training scene
(its `navtrain_16384.pkl`). Here they come from the project's vectorised PDM scorer
(`metrics.pdm.scorer.score_batch`, one call per chunk of entries, no loop over entries), against
each scene's metric cache (built first, resumable, by `metrics.pdm.caching`), so the targets are
the numbers evaluation would give those trajectories.

The scorer takes trajectories at 2 Hz and resamples them to 10 Hz itself, exactly as
`select.interpolate_to_10hz` does; a vocabulary built from 2 Hz logs is piecewise linear between
those knots (`Vocabulary.knot_residual`), so scoring its 2 Hz poses scores its 10 Hz poses.

NC and DDC take values {0, 0.5, 1}; their targets map 0.5 to 0 (GTRS `three_to_two_classes`).
EP is continuous in [0, 1] (float32); the other sub-scores are {0, 1} (uint8). `score` (EPDMS
without EC) is kept as well, for oracle and vocabulary-only comparisons.

Layout, one shard per scene, beside the feature caches (`default_targets_dir`):

```
$NAVSIM_EXP_ROOT/training_cache/scorer_targets_<vocabulary hash[:10]>/
  targets.json                 vocabulary hash and size, scorer settings
  <log_name>/<token>.npz       one array (V,) per sub-metric, plus vocab_hash
```

Shards are written to a temporary file and renamed into place; a run skips the shards that
exist for the same vocabulary, so an interrupted run resumes. Scenes are scored in worker
processes (spawned). Command line:

```
python -m drivefuture_jax.scorer.targets --split navtrain --vocab vocab_16384.npz --workers 16
```

Shapes by name: V vocabulary entries, T2 = 8 poses at 2 Hz.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import sys
import time
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.metrics.pdm import scorer as pdm_scorer
from drivefuture_jax.metrics.pdm import split_caches
from drivefuture_jax.metrics.pdm.metric_cache import load_metric_cache
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.scorer import METRICS, THREE_VALUED
from drivefuture_jax.scorer.vocab import Vocabulary, load_vocabulary

TARGETS_FORMAT = 1
TARGETS_FILE = "targets.json"
CONTINUOUS = ("ego_progress", "score")
"""Targets stored as float32; the other sub-scores are {0, 1} and stored as uint8."""
TARGET_KEYS = (*METRICS, "score")


class TargetsError(NavsimDataError):
  """Targets cannot be built, or a targets folder or shard is unusable."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TargetSettings:
  """How the targets are scored.

  Attributes:
    scorer: the PDM scorer's settings; must be NAVSIM v2 (TL, LK and DDC are v2 sub-scores).
    chunk: vocabulary entries per scorer call (bounds memory; the scores do not depend on it,
      each trajectory is normalised against PDM-Closed alone).
  """

  scorer: pdm_scorer.ScorerConfig = pdm_scorer.ScorerConfig()
  chunk: int = 2048

  def __post_init__(self):
    if self.scorer.version != "v2":
      raise ValueError(
        f"scorer targets need NAVSIM v2 sub-scores (TL, LK, DDC), got version "
        f"{self.scorer.version!r}"
      )
    if int(self.chunk) < 1:
      raise ValueError(f"TargetSettings.chunk must be >= 1, got {self.chunk}")

  def to_dict(self) -> dict:
    cfg = dataclasses.asdict(self.scorer)
    cfg.pop("reactive", None)
    return {"scorer": cfg, "format": TARGETS_FORMAT}


def two_class(values: np.ndarray) -> np.ndarray:
  """{0, 0.5, 1} -> {0, 1}: 0.5 counts as a violation (GTRS `three_to_two_classes`)."""
  values = np.asarray(values, np.float64)
  return np.where(values == 0.5, 0.0, values)


def targets_from_scores(rows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """The stored targets of one scene from `scorer.score` output.

  Args:
    rows: `scorer.score` / `score_batch` result for V trajectories (arrays (V,)).

  Returns:
    `TARGET_KEYS` -> (V,) arrays: float32 for `CONTINUOUS`, uint8 otherwise.
  """
  out = {}
  for key in TARGET_KEYS:
    value = np.asarray(rows[key], np.float64)
    if key in THREE_VALUED:
      value = two_class(value)
    if key in CONTINUOUS:
      out[key] = value.astype(np.float32)
    else:
      if not np.all((value == 0.0) | (value == 1.0)):
        raise TargetsError(f"sub-score {key} has values outside {{0, 1}}: {np.unique(value)}")
      out[key] = value.astype(np.uint8)
  return out


def score_vocabulary(
  cache, poses_2hz: np.ndarray, settings: TargetSettings = TargetSettings()
) -> dict[str, np.ndarray]:
  """Targets of V trajectories in one scene.

  Args:
    cache: the scene's `MetricCache` (v2).
    poses_2hz: (V, 8, 3) local poses at 2 Hz (`Vocabulary.poses_2hz`).
    settings: scorer settings and chunk size.

  Returns:
    `TARGET_KEYS` -> (V,) arrays (see `targets_from_scores`).
  """
  poses_2hz = np.asarray(poses_2hz, np.float64)
  chunks = [poses_2hz[i : i + settings.chunk] for i in range(0, len(poses_2hz), settings.chunk)]
  parts = [
    targets_from_scores(pdm_scorer.score(cache, chunk, config=settings.scorer)) for chunk in chunks
  ]
  return {k: np.concatenate([p[k] for p in parts]) for k in TARGET_KEYS}


# ---------------------------------------------------------------------------------------------
# Shards


def default_targets_dir(vocabulary: Vocabulary, paths: NavsimPaths | None = None) -> Path:
  """`$NAVSIM_EXP_ROOT/training_cache/scorer_targets_<vocabulary hash[:10]>`."""
  paths = NavsimPaths.from_env() if paths is None else paths
  return paths.training_cache() / f"scorer_targets_{vocabulary.content_hash()[:10]}"


def _write_shard(path: Path, targets: Mapping[str, np.ndarray], vocab_hash: str) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
  np.savez_compressed(
    tmp, format=np.asarray(TARGETS_FORMAT), vocab_hash=np.asarray(vocab_hash), **targets
  )
  os.replace(tmp, path)


def shard_is_done(path: Path, vocab_hash: str) -> bool:
  """Whether a shard on disk is complete and belongs to this vocabulary."""
  try:
    with np.load(path, allow_pickle=False) as f:
      return (
        int(f["format"]) == TARGETS_FORMAT
        and str(f["vocab_hash"]) == vocab_hash
        and all(k in f.files for k in TARGET_KEYS)
      )
  except (OSError, KeyError, ValueError, zipfile.BadZipFile):
    return False


def load_shard(path: str | os.PathLike, *, size: int | None = None) -> dict[str, np.ndarray]:
  """Reads one scene's targets: `TARGET_KEYS` -> (V,) arrays.

  Raises:
    TargetsError: the shard is missing, unreadable or of another size.
  """
  try:
    with np.load(path, allow_pickle=False) as f:
      out = {k: f[k] for k in TARGET_KEYS}
  except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
    raise TargetsError(
      f"targets shard {path} is unreadable ({type(e).__name__}: {e}): delete it and run "
      "`python -m drivefuture_jax.scorer.targets` again (finished shards are kept)"
    ) from e
  if size is not None and any(len(v) != size for v in out.values()):
    raise TargetsError(f"targets shard {path} does not hold {size} entries: rebuild it")
  return out


class TargetStore:
  """A targets folder, read scene by scene.

  Args:
    targets_dir: the folder `build_targets` wrote.
    vocabulary: when given, the folder must be this vocabulary's.

  Raises:
    TargetsError: the folder has no targets.json, or is another vocabulary's.
  """

  def __init__(self, targets_dir: str | os.PathLike, vocabulary: Vocabulary | None = None):
    self.targets_dir = Path(targets_dir)
    meta_path = self.targets_dir / TARGETS_FILE
    if not meta_path.is_file():
      raise TargetsError(
        f"{self.targets_dir} holds no scorer targets (no {TARGETS_FILE}): build them with "
        "`python -m drivefuture_jax.scorer.targets --split NAME --vocab FILE`"
      )
    self.meta = json.loads(meta_path.read_text())
    self.vocab_hash = str(self.meta["vocab_hash"])
    self.size = int(self.meta["vocab_size"])
    if vocabulary is not None and vocabulary.content_hash() != self.vocab_hash:
      raise TargetsError(
        f"targets in {self.targets_dir} were built for another vocabulary (hash "
        f"{self.vocab_hash[:10]}, not {vocabulary.content_hash()[:10]}): build them for this one"
      )
    self._files = {
      p.stem: p for p in sorted(self.targets_dir.glob("*/*.npz")) if ".tmp" not in p.name
    }

  @property
  def tokens(self) -> list[str]:
    return list(self._files)

  def __contains__(self, token: str) -> bool:
    return token in self._files

  def __len__(self) -> int:
    return len(self._files)

  def path(self, token: str) -> Path:
    if token not in self._files:
      raise KeyError(f"token {token} has no targets in {self.targets_dir}")
    return self._files[token]

  def __getitem__(self, token: str) -> dict[str, np.ndarray]:
    return load_shard(self.path(token), size=self.size)


# ---------------------------------------------------------------------------------------------
# Building


@dataclasses.dataclass
class TargetReport:
  """Outcome of `build_targets`.

  Attributes:
    targets_dir: the folder.
    files: token -> shard, for every token that has targets now.
    failed: token -> reason (no metric cache, or scoring failed).
    built: shards written by this call; reused: shards found done on disk.
    trajectories_per_second: scored trajectories per wall-clock second of this call's scoring.
  """

  targets_dir: Path
  files: dict[str, Path] = dataclasses.field(default_factory=dict)
  failed: dict[str, str] = dataclasses.field(default_factory=dict)
  built: int = 0
  reused: int = 0
  trajectories_per_second: float = float("nan")

  def summary(self) -> str:
    return (
      f"{len(self.files)} scenes with targets in {self.targets_dir} ({self.built} built, "
      f"{self.reused} reused, {len(self.failed)} failed)"
    )


_WORKER: dict = {}


def _init_worker(poses_2hz: np.ndarray, vocab_hash: str, settings: TargetSettings) -> None:
  _WORKER.update(poses=poses_2hz, vocab_hash=vocab_hash, settings=settings)


def _target_one(task: tuple[str, str, str]) -> tuple[str, str | None]:
  """Scores one scene and writes its shard (runs in a worker, or in-process)."""
  token, cache_path, out_path = task
  try:
    cache = load_metric_cache(cache_path)
    targets = score_vocabulary(cache, _WORKER["poses"], _WORKER["settings"])
    _write_shard(Path(out_path), targets, _WORKER["vocab_hash"])
    return token, None
  except (ValueError, KeyError, OSError) as e:
    return token, f"{type(e).__name__}: {e}"


def _write_meta(targets_dir: Path, vocabulary: Vocabulary, settings: TargetSettings) -> None:
  meta = {
    "vocab_hash": vocabulary.content_hash(),
    "vocab_size": vocabulary.size,
    "vocab": vocabulary.metadata(),
    **settings.to_dict(),
  }
  path = targets_dir / TARGETS_FILE
  if path.is_file():
    old = json.loads(path.read_text())
    if old.get("vocab_hash") != meta["vocab_hash"] or old.get("scorer") != meta["scorer"]:
      raise TargetsError(
        f"{targets_dir} holds targets of another vocabulary or scorer setting: write these to "
        "another folder (--out) or delete it"
      )
    return
  targets_dir.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text(json.dumps(meta, indent=1) + "\n")
  os.replace(tmp, path)


def build_targets(
  split: str | Split,
  vocabulary: Vocabulary,
  *,
  targets_dir: str | os.PathLike | None = None,
  settings: TargetSettings = TargetSettings(),
  paths: NavsimPaths | None = None,
  tokens: Iterable[str] | None = None,
  workers: int = 1,
  progress: bool = True,
) -> TargetReport:
  """Builds (or completes) the targets of a split's scenes for a vocabulary.

  Args:
    split: split name or YAML path, or a resolved `Split`.
    vocabulary: the vocabulary.
    targets_dir: where the shards go (default `default_targets_dir`).
    settings: scorer settings.
    paths: data roots (default: environment; NAVSIM_EXP_ROOT and NUPLAN_MAPS_ROOT needed).
    tokens: only these scenes (default: all of the split's).
    workers: processes for the metric caches and the scoring; 1 works in this process.
    progress: progress bars.

  Returns:
    The report (shards per token, failures with reasons, the scoring rate).
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  targets_dir = Path(targets_dir) if targets_dir else default_targets_dir(vocabulary, paths)
  _write_meta(targets_dir, vocabulary, settings)
  loader = split.scene_loader(paths, sensors=False)
  tokens = list(loader.tokens if tokens is None else tokens)
  caches = split_caches.build_metric_caches(
    loader,
    version=settings.scorer.version,
    paths=paths,
    tokens=tokens,
    workers=workers,
    progress=progress,
  )
  report = TargetReport(targets_dir)
  report.failed.update({t: f"no metric cache: {r}" for t, r in caches.failed.items()})
  vocab_hash = vocabulary.content_hash()
  todo = []
  for token in tokens:
    if token not in caches.files:
      continue
    cache_path = caches.files[token]
    out = targets_dir / cache_path.parent.name / f"{token}.npz"
    if shard_is_done(out, vocab_hash):
      report.files[token] = out
      report.reused += 1
    else:
      todo.append((token, str(cache_path), str(out)))
  init = (vocabulary.poses_2hz, vocab_hash, settings)
  bar = progress_bar(
    total=len(todo), desc="scorer targets", unit="scene", disable=not progress or not todo
  )

  def done(token: str, reason: str | None, out: str) -> None:
    if reason is None:
      report.files[token] = Path(out)
      report.built += 1
    else:
      report.failed[token] = reason
    bar.update(1)

  start = time.perf_counter()
  if workers <= 1 or len(todo) <= 1:
    _init_worker(*init)
    for task in todo:
      done(*_target_one(task), task[2])
  else:
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
      max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=init
    ) as pool:
      futures = {pool.submit(_target_one, task): task[2] for task in todo}
      for fut in concurrent.futures.as_completed(futures):
        done(*fut.result(), futures[fut])
  bar.close()
  elapsed = time.perf_counter() - start
  if report.built:
    report.trajectories_per_second = report.built * vocabulary.size / elapsed
  return report


def main(argv: Sequence[str] | None = None) -> int:
  """`python -m drivefuture_jax.scorer.targets --split NAME --vocab FILE`; exit status."""
  parser = argparse.ArgumentParser(
    prog="python -m drivefuture_jax.scorer.targets", description=__doc__
  )
  parser.add_argument("--split", required=True, help="split name or split YAML path")
  parser.add_argument("--vocab", required=True, type=Path, help="vocabulary .npz")
  parser.add_argument(
    "--out", type=Path, default=None, help="targets folder (default: beside the feature caches)"
  )
  parser.add_argument("--workers", type=int, default=split_caches.default_workers())
  parser.add_argument("--chunk", type=int, default=TargetSettings.chunk)
  parser.add_argument("--max-scenes", type=int, default=None)
  args = parser.parse_args(argv)
  try:
    vocabulary = load_vocabulary(args.vocab)
    split = resolve_split(args.split)
    tokens = None
    if args.max_scenes is not None:
      tokens = split.scene_loader(sensors=False).tokens[: args.max_scenes]
    report = build_targets(
      split,
      vocabulary,
      targets_dir=args.out,
      settings=TargetSettings(chunk=args.chunk),
      tokens=tokens,
      workers=args.workers,
    )
  except NavsimDataError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(report.summary())
  for token, reason in list(report.failed.items())[:5]:
    print(f"  failed {token}: {reason}", file=sys.stderr)
  if report.built:
    print(f"{report.trajectories_per_second:.0f} trajectories/s")
  return 0 if not report.failed else 2


if __name__ == "__main__":
  sys.exit(main())
