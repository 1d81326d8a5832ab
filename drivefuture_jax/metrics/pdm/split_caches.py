"""Parallel, resumable metric-cache building for a split.

Caches live at `$NAVSIM_EXP_ROOT/metric_cache/<v1|v2>/<log_name>/<token>.npz`; a token's cache
depends only on its log frames, its map and the version, so splits share them. Building skips
tokens whose file exists (files are written atomically, so an interrupted run resumes), runs in
worker processes (spawned, so that callers with JAX or threads are safe) and shows a progress bar.

Shapes: none; this module moves files.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import zipfile
from collections.abc import Iterable
from pathlib import Path

from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.maps import get_map
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.scenes import (
  SceneFilter,
  SceneLoader,
  SceneWindow,
  load_synthetic_scene,
  scene_from_window,
)
from drivefuture_jax.metrics.pdm import cache_builder, scene_inputs
from drivefuture_jax.metrics.pdm.metric_cache import (
  CACHE_FORMAT,
  MetricCache,
  cache_format,
  load_metric_cache,
  save_metric_cache,
)
from drivefuture_jax.progress import progress_bar

VERSIONS = ("v1", "v2")
FUTURE_FRAMES = {"v1": 10, "v2": 8}


def cache_root(paths: NavsimPaths, version: str) -> Path:
  """`$NAVSIM_EXP_ROOT/metric_cache/<version>`."""
  if version not in VERSIONS:
    raise ValueError(f"version must be one of {VERSIONS}, got {version!r}")
  return paths.metric_cache() / version


def cache_file(root: Path, log_name: str, token: str) -> Path:
  """Path of one token's cache under a version root."""
  return root / log_name / f"{token}.npz"


@dataclasses.dataclass
class MetricCacheReport:
  """Outcome of `build_metric_caches`.

  Attributes:
    root: the version's cache folder.
    files: token -> cache file, for every token that has a cache now.
    failed: token -> reason, for tokens whose cache could not be built.
    built: caches written by this call; reused: caches found on disk.
    stale: caches found on disk in an older format (rebuilt, counted in `built` too).
  """

  root: Path
  files: dict[str, Path] = dataclasses.field(default_factory=dict)
  failed: dict[str, str] = dataclasses.field(default_factory=dict)
  built: int = 0
  reused: int = 0
  stale: int = 0

  def load(self, token: str) -> MetricCache:
    """The cache of a token (raises KeyError naming the failure when it has none)."""
    if token not in self.files:
      reason = self.failed.get(token, "not in the split")
      raise KeyError(f"token {token} has no metric cache: {reason}")
    return load_metric_cache(self.files[token])


def _task_scene(task):
  kind, payload, scene_filter = task
  if kind == "window":
    return scene_from_window(payload, scene_filter)
  return load_synthetic_scene(payload)


def build_one(task, maps_root: str, version: str, out_path: str) -> tuple[str, str | None]:
  """Builds and writes one cache (runs in a worker).

  Args:
    task: ("window", SceneWindow, SceneFilter) or ("synthetic", pickle path, None).
    maps_root: NUPLAN_MAPS_ROOT.
    version: "v1" or "v2".
    out_path: destination file.

  Returns:
    (token, None) on success, (token, reason) when the scene cannot be cached.
  """
  token = task[1].token if task[0] == "window" else Path(task[1]).stem
  try:
    scene = _task_scene(task)
    future = len(scene.frames) - scene.metadata.num_history_frames
    if version == "v1" and not scene.is_synthetic and future < FUTURE_FRAMES["v1"]:
      raise ValueError(
        f"v1 (PDMS) needs 10 future frames (5 s) but the split gives {future}; score this split "
        "with --metric epdms or use a split with num_future_frames >= 10"
      )
    nuplan_map = get_map(scene.metadata.map_name, maps_root)
    cache = cache_builder.build_metric_cache(
      scene_inputs.scene_inputs(scene, nuplan_map), version=version
    )
    save_metric_cache(cache, out_path)
    return token, None
  except (NavsimDataError, ValueError, KeyError) as e:
    return token, f"{type(e).__name__}: {e}"


def _tasks(loader: SceneLoader, tokens: Iterable[str], scene_filter: SceneFilter):
  out = {}
  for token in tokens:
    if token in loader.windows:
      window: SceneWindow = loader.windows[token]
      log_name = str(window.frames[0].get("log_name", window.log_path.stem))
      out[token] = (("window", window, scene_filter), log_name)
    elif token in loader.synthetic_paths:
      path = loader.synthetic_paths[token]
      out[token] = (("synthetic", str(path), None), None)
    else:
      raise KeyError(f"token {token} is not a scene of the split; check the token list")
  return out


def _current(path: Path) -> bool:
  """Whether a cache file on disk is of this version's format (unreadable ones are rebuilt)."""
  try:
    return cache_format(path) == CACHE_FORMAT
  except (OSError, ValueError, zipfile.BadZipFile):
    return False


def build_metric_caches(
  loader: SceneLoader,
  *,
  version: str,
  paths: NavsimPaths | None = None,
  tokens: Iterable[str] | None = None,
  workers: int | None = None,
  force: bool = False,
  progress: bool = True,
) -> MetricCacheReport:
  """Builds the metric caches of a split's tokens, skipping those already on disk.

  Args:
    loader: the split's scene loader.
    version: "v1" (PDMS, 5 s) or "v2" (EPDMS, 4 s).
    paths: data roots (default: environment); NAVSIM_EXP_ROOT and NUPLAN_MAPS_ROOT are needed.
    tokens: tokens to cache (default: all of the loader's).
    workers: processes; 1 builds in this process; None: `default_workers` of the caches to
      build (the CPUs this process may use, in this process for a few).
    force: rebuild existing caches.
    progress: show a progress bar (`drivefuture_jax.progress`).

  Returns:
    The report (files per token, failures with reasons).
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  root = cache_root(paths, version)
  maps_root = str(paths.require_maps())
  tokens = list(loader.tokens if tokens is None else tokens)
  tasks = _tasks(loader, tokens, loader.scene_filter)
  synthetic_logs = {}
  if any(log is None for _, log in tasks.values()):
    for log, toks in loader.tokens_per_log().items():
      for t in toks:
        synthetic_logs[t] = log
  report = MetricCacheReport(root)
  todo = []
  for token, (task, log) in tasks.items():
    path = cache_file(root, log if log is not None else synthetic_logs[token], token)
    if path.is_file() and not force and _current(path):
      report.files[token] = path
      report.reused += 1
    else:
      report.stale += path.is_file() and not force
      todo.append((token, task, path))
  bar = progress_bar(
    total=len(todo), desc=f"metric cache {version}", disable=not progress or not todo
  )

  def done(token, reason, path):
    if reason is None:
      report.files[token] = path
      report.built += 1
    else:
      report.failed[token] = reason
    bar.update(1)

  if workers is None:
    workers = default_workers(len(todo))
  if workers <= 1 or len(todo) <= 1:
    for _, task, path in todo:
      done(*build_one(task, maps_root, version, str(path)), path)
  else:
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
      futures = {
        pool.submit(build_one, task, maps_root, version, str(path)): path for _, task, path in todo
      }
      for fut in concurrent.futures.as_completed(futures):
        done(*fut.result(), futures[fut])
  bar.close()
  return report


MIN_TASKS_PER_WORKER = 128
"""Metric caches each spawned worker must have to build before it pays: a worker first imports
JAX and SciPy and loads the maps (5-10 s) where a synthetic scene's cache takes 0.2-0.3 s (on a
busy 2-core machine 162 synthetic caches took 48 s in one process and 77 s with 2 workers)."""


def default_workers(tasks: int | None = None) -> int:
  """Worker processes to use by default: the CPUs this process may run on (its affinity mask,
  which a container's or `taskset`'s limit narrows; `os.cpu_count()` where the platform has
  none), and with `tasks` no more than one per `MIN_TASKS_PER_WORKER` of them (1: this
  process)."""
  try:
    n = len(os.sched_getaffinity(0))
  except AttributeError:
    n = os.cpu_count() or 1
  if tasks is not None:
    n = min(n, tasks // MIN_TASKS_PER_WORKER)
  return max(1, n)
