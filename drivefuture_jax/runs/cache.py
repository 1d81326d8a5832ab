"""The feature cache of a config: opened, or built first when missing; and its command line.

  python -m drivefuture_jax.runs.cache --split NAME --config configs/demo.py
      [--cache-dir DIR] [--workers N] [--config.a.b=value ...]

The cache folder is `data.cache_dir`, or `$NAVSIM_EXP_ROOT/training_cache/drivefuture_<hash>`
named by the feature settings (`runs.build.feature_settings`), so two configs with the same
features share one cache.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import jax
import ml_collections
from jax.experimental import multihost_utils

from drivefuture_jax.data.cache import CacheError, FeatureCache, build_cache, default_cache_dir
from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.metrics.pdm.split_caches import default_workers
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config, split_overrides


def cache_dir_of(config: ml_collections.ConfigDict, paths: NavsimPaths):
  """The config's cache folder: `data.cache_dir`, or the default one of its feature settings."""
  return config.data.cache_dir or default_cache_dir(build.feature_settings(config), paths)


def open_feature_cache(
  config: ml_collections.ConfigDict,
  split: str | Split,
  *,
  paths: NavsimPaths | None = None,
  progress: bool = True,
) -> FeatureCache:
  """The feature cache of `split` for `config`'s feature settings, built first when missing.

  Training reads only the cache ("cache-only", as the paper trains); a missing cache, or one
  missing this split, is built here with a progress bar (resumable if interrupted). With several
  processes, the first builds it and the others wait.
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  settings = build.feature_settings(config)
  cache_dir = cache_dir_of(config, paths)
  # The cache's manifest names builds by the resolved split's name (a YAML path's stem).
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  try:
    return FeatureCache(cache_dir, split=split.name, settings=settings)
  except CacheError:
    pass
  if jax.process_index() == 0:
    workers = cache_workers(config)
    print(
      f"feature cache of split {split.name!r} not found in {cache_dir}: building it now "
      f"({workers} workers)",
      flush=True,
    )
    report = build_cache(split, settings, cache_dir, workers, paths=paths, progress=progress)
    print(report.summary(), flush=True)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("feature cache built")
  return FeatureCache(cache_dir, split=split.name, settings=settings)


def cache_workers(config) -> int:
  """`data.cache_workers`, no more than the CPUs this process may use (0: build in-process)."""
  return min(int(config.data.cache_workers), default_workers())


def main(argv: Sequence[str] | None = None) -> int:
  """`python -m drivefuture_jax.runs.cache --split NAME --config CONFIG [--config.a.b=v ...]`.

  Returns:
    Exit status (0 on success, 1 on a data error).
  """
  parser = argparse.ArgumentParser(prog="python -m drivefuture_jax.runs.cache", description=__doc__)
  parser.add_argument("--split", required=True, help="split name or split YAML path")
  parser.add_argument("--config", required=True, help="config file, e.g. configs/demo.py")
  parser.add_argument("--cache-dir", default=None, help="default: config data.cache_dir")
  parser.add_argument(
    "--workers",
    type=int,
    default=None,
    help="default: data.cache_workers, at most the CPUs this process may use",
  )
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")
  args, rest = parser.parse_known_args(argv)
  overrides, unknown = split_overrides(rest)
  if unknown:
    parser.error(f"unknown arguments {' '.join(unknown)} (overrides are --config.a.b=value)")
  config = load_config(args.config, overrides)
  workers = args.workers if args.workers is not None else cache_workers(config)
  try:
    paths = NavsimPaths.from_env()
    cache_dir = args.cache_dir or cache_dir_of(config, paths)
    report = build_cache(
      args.split,
      build.feature_settings(config),
      cache_dir,
      workers,
      paths=paths,
      progress=not args.no_progress,
    )
  except NavsimDataError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(report.summary())
  return 0


if __name__ == "__main__":
  sys.exit(main())
