"""Input pipeline: grain datasets over the feature cache, delivered as sharded device batches.

```
cache entries --(shard by JAX process)--> shuffle(seed, reshuffled each epoch)
  --> read + JPEG decode --> batch (train: drop_remainder; eval: pad + `valid` mask)
  --> repeat (epochs) --> grain prefetch (threads, or worker processes) --> device_put(sharding)
```

`train_dataset` / `eval_dataset` build the `grain.MapDataset`s (host, numpy);
`BatchIterator` moves their batches onto devices with a `jax.sharding.Sharding` (the batch axis
on the mesh's `data` axis) and saves and restores its position, so a resumed run sees exactly
the batch it would have seen next. The training batch is a dict whose keys are the fields of
`drivefuture_jax.training.loss.Batch` plus `token` ((B,) str, kept on the host); evaluation
batches add `valid` (B,) bool, false on padding.

Multi-host: every process reads `1 / process_count` of the tokens and builds its part of the
global batch (`jax.make_array_from_process_local_data`); all processes see the same number of
batches.

Shapes by name: B batch (per process for host batches, global on devices), F frames, V views.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import grain
import numpy as np

from drivefuture_jax.data.cache import FeatureCache, decode_entry, load_entry

BATCH_FIELDS = (
  "images",
  "status",
  "ego_motion",
  "trajectory",
  "bev_labels",
  "future_images",
  "has_future",
)
"""Fields of `drivefuture_jax.training.loss.Batch`, in its order."""

EXTRA_FIELDS = ("has_trajectory", "agent_states", "agent_labels")
"""Cached fields a batch may carry on request (`extra_fields`)."""

HOST_FIELDS = ("token",)
"""Fields kept as numpy on the host (strings)."""


def mark_absl_flags_parsed() -> None:
  """Marks absl flags parsed, which grain's worker processes need (grain #1355, #1360).

  Without it, a worker raises `UnparsedFlagAccessError` when the main program did not run
  `absl.app`. A no-op when the flags are already parsed.
  """
  from absl import flags

  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()


@dataclasses.dataclass(frozen=True)
class _CacheSource:
  """Random-access source of entries: `index -> (decoded features, valid)`; index -1 pads."""

  cache_dir: str
  relative_paths: np.ndarray
  indices: np.ndarray
  image_size: tuple[int, int]
  fields: tuple[str, ...]
  with_valid: bool

  def __len__(self) -> int:
    return int(self.indices.shape[0])

  def __getitem__(self, position: int) -> dict[str, np.ndarray]:
    index = int(self.indices[position])
    valid = index >= 0
    path = Path(self.cache_dir) / str(self.relative_paths[index if valid else 0])
    features = decode_entry(load_entry(path), self.image_size)
    out = {key: np.asarray(features[key]) for key in self.fields}
    out["token"] = np.asarray(features["token"] if valid else "")
    if self.with_valid:
      out["valid"] = np.bool_(valid)
    return out


def _fields(extra_fields: Sequence[str]) -> tuple[str, ...]:
  unknown = [f for f in extra_fields if f not in EXTRA_FIELDS]
  if unknown:
    raise ValueError(f"extra_fields {unknown} are not cached; choose from {EXTRA_FIELDS}")
  return (*BATCH_FIELDS, *extra_fields)


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
  if process_index is None or process_count is None:
    import jax

    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
  if not 0 <= process_index < process_count:
    raise ValueError(f"process_index {process_index} is not in [0, {process_count})")
  return process_index, process_count


def _process_batch(
  global_batch_size: int, process_index: int | None, process_count: int | None
) -> tuple[int, int, int]:
  """(this process, processes, per-process batch) after checking the global batch divides."""
  p, n = _process(process_index, process_count)
  if global_batch_size % n:
    raise ValueError(f"global batch {global_batch_size} is not divisible by {n} processes")
  return p, n, global_batch_size // n


def _per_process_tokens(num_tokens: int, process_count: int) -> int:
  """Tokens each process reads: the list is cut to a multiple of `process_count`."""
  return (num_tokens - num_tokens % process_count) // process_count


def steps_per_epoch(
  num_tokens: int, global_batch_size: int, process_count: int | None = None
) -> int:
  """Training batches per epoch of a cache of `num_tokens` (what `train_dataset` yields).

  Args:
    num_tokens: tokens in the training feature cache.
    global_batch_size: B over all processes.
    process_count: processes (default `jax.process_count()`).
  """
  _, n, per_process = _process_batch(global_batch_size, 0, process_count)
  return _per_process_tokens(num_tokens, n) // per_process


def _source(
  cache: FeatureCache, indices: np.ndarray, fields: tuple[str, ...], with_valid: bool
) -> _CacheSource:
  return _CacheSource(
    cache_dir=str(cache.cache_dir),
    relative_paths=np.asarray(cache.relative_paths(), dtype=np.str_),
    indices=np.asarray(indices, dtype=np.int64),
    image_size=cache.settings.image_size,
    fields=fields,
    with_valid=with_valid,
  )


def train_dataset(
  cache: FeatureCache,
  *,
  batch_size: int,
  seed: int,
  num_epochs: int | None = None,
  process_index: int | None = None,
  process_count: int | None = None,
  extra_fields: Sequence[str] = (),
) -> grain.MapDataset:
  """Shuffled, batched training data of one JAX process.

  Each epoch is shuffled anew (grain folds the epoch into the seed) and batched on its own, the
  last incomplete batch dropped. Tokens are dealt to processes round robin after cutting the
  list to a multiple of `process_count`, so every process has equally many batches.

  Args:
    cache: the feature cache (of the training split).
    batch_size: B per process (the global batch divided by `process_count`).
    seed: shuffle seed.
    num_epochs: epochs; None repeats forever.
    process_index: this process (default `jax.process_index()`).
    process_count: processes (default `jax.process_count()`).
    extra_fields: cached fields to add (`EXTRA_FIELDS`).

  Returns:
    MapDataset of dicts: `BATCH_FIELDS` + `extra_fields` arrays with a leading (B,) axis, and
    `token` (B,) str.
  """
  p, n = _process(process_index, process_count)
  per_process = _per_process_tokens(len(cache), n)
  usable = per_process * n
  if per_process < batch_size:
    raise ValueError(
      f"feature cache {cache.cache_dir} has {len(cache)} tokens: {per_process} per process, "
      f"fewer than one batch of {batch_size}; lower the batch size or cache more tokens"
    )
  indices = np.arange(usable)[p::n]
  ds = grain.MapDataset.source(_source(cache, indices, _fields(extra_fields), False))
  ds = ds.shuffle(seed=seed).batch(batch_size, drop_remainder=True)
  return ds.repeat(num_epochs)


def eval_dataset(
  cache: FeatureCache,
  *,
  batch_size: int,
  process_index: int | None = None,
  process_count: int | None = None,
  extra_fields: Sequence[str] = (),
) -> grain.MapDataset:
  """Every token once, in cache order, in padded batches with a validity mask.

  The token list is padded to a multiple of `batch_size * process_count`; padding repeats the
  first entry with `valid` false and `token` "". Process p takes tokens p, p + n, ...

  Args:
    cache: the feature cache (of the evaluation split).
    batch_size: B per process.
    process_index: this process (default `jax.process_index()`).
    process_count: processes (default `jax.process_count()`).
    extra_fields: cached fields to add (`EXTRA_FIELDS`).

  Returns:
    MapDataset of dicts as `train_dataset`'s plus `valid` (B,) bool.
  """
  p, n = _process(process_index, process_count)
  if len(cache) == 0:
    raise ValueError(f"feature cache {cache.cache_dir} holds no tokens to evaluate")
  total = math.ceil(len(cache) / (batch_size * n)) * batch_size * n
  indices = np.full((total,), -1, np.int64)
  indices[: len(cache)] = np.arange(len(cache))
  ds = grain.MapDataset.source(_source(cache, indices[p::n], _fields(extra_fields), True))
  return ds.batch(batch_size, drop_remainder=True)


def to_iter_dataset(
  dataset: grain.MapDataset, *, num_workers: int = 0, prefetch: int = 2, num_threads: int = 1
) -> grain.IterDataset:
  """Iterates a batched MapDataset with threads, or with worker processes when `num_workers`.

  Args:
    dataset: `train_dataset` or `eval_dataset`.
    num_workers: grain worker processes (0: threads in this process).
    prefetch: batches buffered (per worker with processes).
    num_threads: threads reading batches (in each worker with processes).

  Returns:
    The IterDataset; its iterators have `get_state` and `set_state`.
  """
  read = grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=max(prefetch, 1))
  ds = dataset.to_iter_dataset(read)
  if num_workers > 0:
    mark_absl_flags_parsed()
    options = grain.MultiprocessingOptions(
      num_workers=num_workers, per_worker_buffer_size=max(prefetch, 1)
    )
    ds = ds.mp_prefetch(options)
  return ds


def to_device(batch: Mapping[str, np.ndarray], sharding: Any = None) -> dict[str, Any]:
  """Host batch -> global device arrays (`HOST_FIELDS` stay numpy).

  Args:
    batch: per-process host batch, leading axis B.
    sharding: a `jax.sharding.Sharding` of the batch axis (e.g. `NamedSharding(mesh,
      P("data"))`); None puts the arrays on the default device.

  Returns:
    Dict of `jax.Array`s (global batch across processes) and the host fields.
  """
  import jax

  out = {}
  for key, value in batch.items():
    if key in HOST_FIELDS:
      out[key] = np.asarray(value)
    elif sharding is None:
      out[key] = jax.device_put(value)
    else:
      out[key] = jax.make_array_from_process_local_data(sharding, np.asarray(value))
  return out


class BatchIterator:
  """Device batches from a grain dataset, with an exact, saveable position.

  Up to `device_prefetch` batches are transferred ahead of use (transfers are asynchronous);
  `get_state` returns the position of the next batch `__next__` will return, so that
  `set_state` on a fresh iterator of the same dataset resumes exactly there.

  Args:
    dataset: an IterDataset (`to_iter_dataset`).
    sharding: see `to_device`.
    device_prefetch: batches transferred ahead (0: transfer on demand).
  """

  def __init__(self, dataset: grain.IterDataset, sharding: Any = None, device_prefetch: int = 1):
    self._iterator = iter(dataset)
    self._sharding = sharding
    self._device_prefetch = max(int(device_prefetch), 0)
    self._queue: collections.deque = collections.deque()
    self._exhausted = False

  def __iter__(self) -> BatchIterator:
    return self

  def _fetch(self) -> bool:
    if self._exhausted:
      return False
    state = copy.deepcopy(self._iterator.get_state())
    try:
      batch = next(self._iterator)
    except StopIteration:
      self._exhausted = True
      return False
    self._queue.append((state, to_device(batch, self._sharding)))
    return True

  def __next__(self) -> dict[str, Any]:
    if not self._queue and not self._fetch():
      raise StopIteration
    _, batch = self._queue.popleft()
    while len(self._queue) < self._device_prefetch and self._fetch():
      pass
    return batch

  def get_state(self) -> dict[str, Any]:
    """Position of the next batch (a JSON-serialisable dict)."""
    if self._queue:
      return copy.deepcopy(self._queue[0][0])
    return copy.deepcopy(self._iterator.get_state())

  def set_state(self, state: Mapping[str, Any]) -> None:
    """Moves to a position from `get_state` (of an iterator over the same dataset)."""
    self._queue.clear()
    self._exhausted = False
    self._iterator.set_state(copy.deepcopy(dict(state)))

  def close(self) -> None:
    """Stops grain's worker processes (if any)."""
    self._queue.clear()
    close = getattr(self._iterator, "close", None)
    if close is not None:
      close()


def train_iterator(
  cache: FeatureCache,
  *,
  global_batch_size: int,
  seed: int,
  sharding: Any = None,
  num_epochs: int | None = None,
  num_workers: int = 0,
  prefetch: int = 2,
  num_threads: int = 1,
  device_prefetch: int = 1,
  extra_fields: Sequence[str] = (),
  process_index: int | None = None,
  process_count: int | None = None,
) -> BatchIterator:
  """The training input: shuffled, sharded device batches (`Batch(**batch)` after popping
  `token`).

  Args:
    cache: the feature cache of the training split.
    global_batch_size: B over all processes (divisible by `process_count`).
    seed: shuffle seed.
    sharding: sharding of the batch axis, e.g. `NamedSharding(mesh, P("data"))`.
    num_epochs: None repeats forever.
    num_workers: grain worker processes (config `data.num_workers`).
    prefetch: batches buffered per worker (config `data.prefetch`).
    num_threads: reading threads (per worker).
    device_prefetch: batches transferred to devices ahead of use.
    extra_fields: cached fields to add (`EXTRA_FIELDS`).
    process_index: this process (default `jax.process_index()`).
    process_count: processes (default `jax.process_count()`).

  Returns:
    The iterator.
  """
  p, n, per_process = _process_batch(global_batch_size, process_index, process_count)
  ds = train_dataset(
    cache,
    batch_size=per_process,
    seed=seed,
    num_epochs=num_epochs,
    process_index=p,
    process_count=n,
    extra_fields=extra_fields,
  )
  ds = to_iter_dataset(ds, num_workers=num_workers, prefetch=prefetch, num_threads=num_threads)
  return BatchIterator(ds, sharding, device_prefetch)


def eval_iterator(
  cache: FeatureCache,
  *,
  global_batch_size: int,
  sharding: Any = None,
  num_workers: int = 0,
  prefetch: int = 2,
  num_threads: int = 1,
  device_prefetch: int = 1,
  extra_fields: Sequence[str] = (),
  process_index: int | None = None,
  process_count: int | None = None,
) -> BatchIterator:
  """One pass over every token in padded batches; `valid` marks the real ones.

  Args: as `train_iterator` (no seed, no epochs).

  Returns:
    The iterator.
  """
  p, n, per_process = _process_batch(global_batch_size, process_index, process_count)
  ds = eval_dataset(
    cache,
    batch_size=per_process,
    process_index=p,
    process_count=n,
    extra_fields=extra_fields,
  )
  ds = to_iter_dataset(ds, num_workers=num_workers, prefetch=prefetch, num_threads=num_threads)
  return BatchIterator(ds, sharding, device_prefetch)
