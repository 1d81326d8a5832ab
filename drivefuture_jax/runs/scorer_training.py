"""`train.py` with a scorer config: the GTRS-Dense scorer trained end to end, and restored.

`train_scorer_run(config, workdir)` (train.py dispatches here when the config has a `scorer`
section: configs/scorer_demo.py, configs/scorer_navtrain.py) runs, each step reusing what an
earlier run left:

  1. the feature cache of `data.train_split` (`runs.cache.open_feature_cache`, built if missing);
  2. the training vocabulary: `scorer.vocab_file`, or k-means of `scorer.vocab_split`'s human
     trajectories (the cache's, when it is the training split) at `scorer.vocab_size`;
  3. the inference vocabulary: `scorer.inference_vocab_file`, or k-means at
     `scorer.inference_vocab_size` (0: none); both are kept in the workdir;
  4. the targets (`scorer.targets.build_targets`: shards that exist are kept) in
     `scorer.targets_dir`, default beside the feature caches (`targets.default_targets_dir`);
  5. `scorer.training.train_scorer`, with a checkpoint (`training.checkpointing.Checkpointer`)
     after every epoch and at the end, and the history in metrics.jsonl / TensorBoard.

Workdir:

```
<workdir>/
  config.json            the config (`runs.build.record`)
  scorer_run.json        vocabulary hashes, targets folder, scenes, steps, finished or not
  vocab_train.npz        the training vocabulary (`scorer.vocab.save_vocabulary`)
  vocab_inference.npz    the vocabulary scored with the proposals at inference (if any)
  checkpoints/<step>/    the TrainState (params, Adam state, step, rng)
  metrics.jsonl, tensorboard/
```

A rerun of a finished workdir trains nothing (it says so). An interrupted run resumes from its
last checkpoint (at most one epoch lost) bit for bit: the batch order is fixed by (seed, epoch)
and the vocabulary dropout by the step. A workdir with a checkpoint of another `scorer` or
`model` section is refused.

`load_trained_scorer(workdir)` restores a finished (or any checkpointed) scorer run for
evaluate.py's `--scorer`; `check_scorer_inputs` refuses a scorer whose images differ from the
planner's feature cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Callable

import jax
import ml_collections
import numpy as np
from flax import nnx

from drivefuture_jax.data.cache import FeatureCache
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.runs import build
from drivefuture_jax.runs.cache import open_feature_cache
from drivefuture_jax.runs.configs import load_run_config
from drivefuture_jax.runs.scorer import ScorerSettings, scorer_settings
from drivefuture_jax.scorer.model import (
  ScorerModelConfig,
  abstract_scorer,
  build_scorer,
)
from drivefuture_jax.scorer.targets import TargetStore, build_targets, default_targets_dir
from drivefuture_jax.scorer.training import ScorerData, scorer_optimizer, train_scorer
from drivefuture_jax.scorer.vocab import (
  Vocabulary,
  build_vocabulary,
  human_trajectories,
  load_vocabulary,
  save_vocabulary,
  trajectories_from_cache,
)
from drivefuture_jax.training.checkpointing import (
  Checkpointer,
  CheckpointError,
  abstract_like,
  check_config_matches,
  save_config_json,
)
from drivefuture_jax.training.logging import MetricLogger
from drivefuture_jax.training.state import TrainState

VOCAB_FILE = "vocab_train.npz"
INFERENCE_VOCAB_FILE = "vocab_inference.npz"
RUN_FILE = "scorer_run.json"
CHECKED_SECTIONS = ("scorer", "model")
"""Sections a rerun must share with the workdir's config.json (the scorer, its feature sizes)."""
IMAGE_FIELDS = ("image_size", "crop_top_bottom", "crop_sides")
"""Feature settings the scorer's images depend on: a planner cache must agree on them."""


def is_scorer_config(config: ml_collections.ConfigDict) -> bool:
  """Whether `config` trains the scorer (it has a `scorer` section)."""
  return "scorer" in config


@dataclasses.dataclass(frozen=True)
class ScorerRunResult:
  """Outcome of `train_scorer_run`.

  Attributes:
    workdir: the run folder.
    step: the step of its final checkpoint.
    trained: False when the workdir was finished already and nothing was trained.
    history: the history rows of this call (empty when nothing was trained).
  """

  workdir: pathlib.Path
  step: int
  trained: bool
  history: list[dict]


def _say(progress: bool, text: str) -> None:
  if progress and jax.process_index() == 0:
    print(text, flush=True)


def _read_run_file(workdir: pathlib.Path) -> dict:
  path = workdir / RUN_FILE
  return json.loads(path.read_text()) if path.is_file() else {}


def _write_run_file(workdir: pathlib.Path, info: dict) -> None:
  path = workdir / RUN_FILE
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
  os.replace(tmp, path)


def _vocabulary(
  out: pathlib.Path,
  source: pathlib.Path | None,
  size: int,
  *,
  trajectories: Callable[[], np.ndarray],
  split: str,
  seed: int,
  what: str,
  progress: bool,
) -> Vocabulary:
  """The workdir's vocabulary `out`: kept from an earlier run, copied from `source`, or built.

  A kept file is used when it is what the settings ask for (the source file's content, or the
  size, seed and split); otherwise it is replaced (only possible before training started: a
  workdir with a checkpoint refuses other settings).
  """
  wanted = None if source is None else load_vocabulary(source)
  if out.is_file():
    kept = load_vocabulary(out)
    if wanted is not None:
      same = kept.content_hash() == wanted.content_hash()
    else:
      same = (kept.size, kept.seed, kept.split) == (size, seed, split)
    if same:
      _say(progress, f"{what} vocabulary: {kept.size} entries, kept from {out}")
      return kept
    _say(progress, f"{what} vocabulary in {out} is not the configured one: replacing it")
  if wanted is not None:
    vocab = wanted
    note = f" (scorer.{what}_vocab_size {size} is not used)" if vocab.size != size else ""
    _say(progress, f"{what} vocabulary: {vocab.size} entries from {source}{note}")
  else:
    vocab = build_vocabulary(trajectories(), size, split=split, seed=seed, progress=progress)
    _say(
      progress,
      f"{what} vocabulary: {vocab.size} entries, k-means of {vocab.num_source} human "
      f"trajectories of {split} (seed {seed}, {vocab.iterations} iterations)",
    )
  save_vocabulary(vocab, out)
  return vocab


def _trajectory_source(cache: FeatureCache, split: str, paths: NavsimPaths, progress: bool):
  """The human trajectories to cluster, read once: the cache's when `split` is its split."""
  memo: dict[str, np.ndarray] = {}

  def trajectories() -> np.ndarray:
    if "x" not in memo:
      if split == cache.split:
        memo["x"] = trajectories_from_cache(cache, progress=progress)
      else:
        memo["x"] = human_trajectories(split, paths=paths, progress=progress)
    return memo["x"]

  return trajectories


def _abstract_state(model_config: ScorerModelConfig, settings: ScorerSettings):
  """(graphdef, abstract TrainState) of the scorer, without initialising it."""
  graphdef, params = abstract_scorer(model_config)
  optimizer = scorer_optimizer(settings.train)
  state = jax.eval_shape(
    lambda p: TrainState.create(p, optimizer, seed=settings.train.seed, ema=False), params
  )
  return graphdef, state


def _device_sharding() -> jax.sharding.Sharding:
  return jax.sharding.SingleDeviceSharding(jax.devices()[0])


def train_scorer_run(
  config: ml_collections.ConfigDict,
  workdir: str | os.PathLike,
  *,
  progress: bool = True,
  max_steps: int | None = None,
) -> ScorerRunResult:
  """Trains the scorer of `config` in `workdir` (see the module docstring for the steps).

  Args:
    config: a config with a `scorer` section (configs/scorer_demo.py).
    workdir: the run folder (created; an existing run resumes or, when finished, is kept).
    progress: progress bars and a line per step of the pipeline.
    max_steps: stop after this many training steps in total (default: the epochs').

  Returns:
    The run's final step, and whether this call trained.

  Raises:
    CheckpointError: the workdir holds a run of another scorer or model section.
    NavsimDataError: data, vocabularies or targets are unusable (subclasses say which).
  """
  settings = scorer_settings(config)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  record = build.record(config)
  previous = _read_run_file(workdir)
  checkpointer = Checkpointer(workdir, max_to_keep=2)
  try:
    latest = checkpointer.latest_step()
    if latest is not None:
      # Before the first checkpoint the settings may change (a run that failed on its data).
      check_config_matches(workdir, record, sections=CHECKED_SECTIONS)
    if previous.get("finished") and previous.get("max_steps") == max_steps and latest is not None:
      _say(
        progress,
        f"scorer run {workdir} already finished at step {latest}: not training again (delete "
        f"{workdir / 'checkpoints'} and {workdir / RUN_FILE} to train it again)",
      )
      return ScorerRunResult(workdir, int(latest), False, [])
    save_config_json(workdir, record)

    paths = NavsimPaths.from_env()
    cache = open_feature_cache(config, config.data.train_split, paths=paths, progress=progress)
    vs = settings.vocabulary
    trajectories = _trajectory_source(cache, vs.vocab_split, paths, progress)
    common = dict(trajectories=trajectories, split=vs.vocab_split, seed=vs.vocab_seed)
    vocab = _vocabulary(
      workdir / VOCAB_FILE,
      vs.vocab_file,
      vs.vocab_size,
      what="training",
      progress=progress,
      **common,
    )
    inference = None
    if vs.inference_vocab_file is not None or vs.inference_vocab_size > 0:
      inference = _vocabulary(
        workdir / INFERENCE_VOCAB_FILE,
        vs.inference_vocab_file,
        vs.inference_vocab_size,
        what="inference",
        progress=progress,
        **common,
      )
    else:
      _say(progress, "inference vocabulary: none (scorer.inference_vocab_size = 0)")

    targets_dir = vs.targets_dir or default_targets_dir(vocab, paths)
    report = build_targets(
      cache.split,
      vocab,
      targets_dir=targets_dir,
      settings=settings.targets,
      paths=paths,
      tokens=cache.tokens,
      workers=vs.target_workers,
      progress=progress,
    )
    kept = "; all kept from an earlier run" if not report.built and report.reused else ""
    _say(progress, f"scorer targets: {report.summary()}{kept}")
    if report.built:
      _say(progress, f"  {report.trajectories_per_second:.0f} trajectories/s")
    for token, reason in list(report.failed.items())[:3]:
      _say(progress, f"  no targets for {token}: {reason}")

    data = ScorerData(cache, TargetStore(targets_dir, vocab))
    t = settings.train
    per_epoch = len(data) // t.batch_size
    total = per_epoch * t.epochs if max_steps is None else min(max_steps, per_epoch * t.epochs)
    info = {
      "finished": False,
      "max_steps": max_steps,
      "total_steps": total,
      "scenes": len(data),
      "train_split": cache.split,
      "feature_cache": str(cache.cache_dir),
      "targets_dir": str(targets_dir),
      "vocab_size": vocab.size,
      "vocab_hash": vocab.content_hash(),
      "inference_vocab_size": 0 if inference is None else inference.size,
      "inference_vocab_hash": None if inference is None else inference.content_hash(),
    }
    _write_run_file(workdir, info)

    graphdef, abstract = _abstract_state(settings.model, settings)
    state = None
    if latest is not None:
      state, _ = checkpointer.restore(abstract_like(abstract, _device_sharding()))
      _say(progress, f"resuming scorer training at step {latest} of {total}")
    model = _initial_model(settings, graphdef, state)
    _say(
      progress,
      f"scorer training: {len(data)} scenes, batch {t.batch_size}, {per_epoch} steps per epoch, "
      f"{total} steps, {vocab.size} vocabulary entries ({t.vocab_keep:.0%} per step)",
    )
    logger = MetricLogger(workdir, enabled=jax.process_index() == 0)

    def on_log(_, row):
      logger.write(row["step"], {k: v for k, v in row.items() if k != "step"})

    def on_epoch(s, _):
      checkpointer.save(int(s.step), s)

    try:
      state, history = train_scorer(
        model,
        data,
        vocab.poses,
        t,
        max_steps=max_steps,
        state=state,
        progress=progress,
        on_log=on_log,
        on_epoch=on_epoch,
      )
    finally:
      logger.close()
    step = int(state.step)
    if checkpointer.latest_step() != step:
      checkpointer.save(step, state)
    _write_run_file(workdir, {**info, "finished": True, "step": step})
    if history:
      _say(progress, f"scorer training finished at step {step}: loss {history[-1]['loss']:.4f}")
    return ScorerRunResult(workdir, step, True, history)
  finally:
    checkpointer.close()


def _initial_model(settings: ScorerSettings, graphdef, state) -> nnx.Module:
  """The model train_scorer starts from: fresh parameters, or the restored state's."""
  if state is None:
    return build_scorer(settings.model, seed=settings.train.seed)
  return nnx.merge(graphdef, state.params)


# ---------------------------------------------------------------------------------------------
# Restoring


@dataclasses.dataclass(frozen=True)
class LoadedScorer:
  """A trained scorer, ready for `scorer.select.score_proposals`.

  Attributes:
    graphdef, params: the model (merge them inside jit).
    config: the run's config.
    settings: its typed `scorer` section (selection weights, default candidates).
    vocabulary: the inference vocabulary, or None.
    workdir: the run folder; step: the checkpoint's step.
  """

  graphdef: nnx.GraphDef
  params: nnx.State
  config: ml_collections.ConfigDict
  settings: ScorerSettings
  vocabulary: Vocabulary | None
  workdir: pathlib.Path
  step: int

  @property
  def identity(self) -> str:
    """`<resolved workdir> step <N>`, as evaluation records it."""
    return f"{self.workdir.resolve()} step {self.step}"


def load_trained_scorer(workdir: str | os.PathLike) -> LoadedScorer:
  """Restores a scorer run's latest checkpoint and its inference vocabulary.

  Raises:
    CheckpointError: `workdir` is missing, is not a scorer run (a planner run, say), or has no
      checkpoint that fits its config.
  """
  path = pathlib.Path(workdir)
  config = scorer_run_config(path)
  train = f"python train.py --config configs/scorer_demo.py --workdir {path}"
  settings = scorer_settings(config)
  graphdef, abstract = _abstract_state(settings.model, settings)
  checkpointer = Checkpointer(path)
  try:
    step = checkpointer.latest_step()
    if step is None:
      raise CheckpointError(f"scorer run {path} has no checkpoint yet: finish it with {train}")
    state, _ = checkpointer.restore(abstract_like(abstract, _device_sharding()), step)
  finally:
    checkpointer.close()
  vocab_path = path / INFERENCE_VOCAB_FILE
  vocabulary = load_vocabulary(vocab_path) if vocab_path.is_file() else None
  return LoadedScorer(graphdef, state.params, config, settings, vocabulary, path, int(step))


def scorer_run_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
  """The config.json of a scorer run.

  Raises:
    CheckpointError: `workdir` does not exist, or is not a scorer run (a planner run, say).
  """
  path = pathlib.Path(workdir)
  train = f"python train.py --config configs/scorer_demo.py --workdir {path}"
  if not path.is_dir():
    raise CheckpointError(f"scorer run {path} does not exist; train one: {train}")
  config = load_run_config(path)
  if not is_scorer_config(config):
    raise CheckpointError(
      f"{path} is not a scorer run (its config.json has no scorer section; a planner run?): "
      f"pass the workdir of a scorer training, e.g. {train}"
    )
  return config


def default_candidates(workdir: str | os.PathLike) -> str:
  """The `scorer.candidates` a scorer run was trained with (evaluation's default)."""
  return scorer_settings(scorer_run_config(workdir)).candidates


def check_scorer_inputs(scorer: LoadedScorer, config: ml_collections.ConfigDict) -> None:
  """Refuses a scorer whose images are not those of `config`'s feature cache.

  The scorer reads the planner's evaluation cache: its image size and crops must be the ones it
  was trained on, its views those of the cache, its frames at most the cache's.

  Raises:
    CheckpointError: naming the differing settings.
  """
  mine = dataclasses.asdict(build.feature_settings(scorer.config))
  theirs = dataclasses.asdict(build.feature_settings(config))
  diff = [
    f"{k}: scorer {mine[k]!r} vs planner {theirs[k]!r}"
    for k in IMAGE_FIELDS
    if mine[k] != theirs[k]
  ]
  m = scorer.settings.model
  if m.num_views != int(config.model.num_views):
    diff.append(f"views: scorer {m.num_views} vs planner {int(config.model.num_views)}")
  if m.num_frames > int(config.model.num_frames):
    diff.append(f"frames: scorer {m.num_frames} vs planner {int(config.model.num_frames)}")
  if diff:
    raise CheckpointError(
      f"scorer run {scorer.workdir} was trained on other features than the planner's cache "
      f"({'; '.join(diff)}): train a scorer with the planner's data settings (its model.* image "
      "fields and data.crop_*)"
    )
