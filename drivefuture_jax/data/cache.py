"""Feature cache: every token's features computed once, so that training reads only the cache.

Layout of a cache folder (one per feature-settings hash; several splits may share it):

```
<cache_dir>/
  settings.json              feature settings, their content hash and the format version
  manifest.json              token -> log, and per split its tokens and the skipped tokens
  <log_name>/<token>.npz     one entry per token (numpy .npz, no pickles)
```

An entry holds the six panoramas (current and previous frame x front and rear, then the future
frame's two) JPEG-encoded back to back in `jpeg_data` (uint8) with `jpeg_offsets` (7,) int64
bounds (a missing future frame has empty slots), `bev_labels` as uint8 and the other features as
their own arrays (see `features.FEATURE_KEYS`). A cache of `perception="bev_raster"` holds no
images: `raster` and `future_raster` are the rasters' {0, 1} channels packed into bits
(`np.packbits` over the channel axis, `raster_channels` the channel count), exact and about 1/8
of the raster's bytes. Entries are written to a temporary file and
renamed into place, so an interrupted build never leaves a half entry; a new build of the same
settings skips the tokens whose entry exists. `settings.json` is written before the first entry,
and a cache whose settings differ is refused. Tokens whose camera images are missing are skipped
and listed in the manifest and the report.

Command line (from a config): `python -m drivefuture_jax.runs.cache --split NAME --config
configs/demo.py` (`--cache-dir DIR`, `--workers N`, `--config.a.b=value` overrides).
"""

from __future__ import annotations

import dataclasses
import io
import json
import multiprocessing
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from drivefuture_jax.data import maps
from drivefuture_jax.data.errors import NavsimDataError, SensorFileError
from drivefuture_jax.data.features import FeatureSettings, compute_features
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.scenes import (
  SceneWindow,
  load_synthetic_scene,
  load_synthetic_scene_metadata,
  scene_from_window,
)
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.progress import progress_bar

CACHE_FORMAT_VERSION = 1
SETTINGS_FILE = "settings.json"
MANIFEST_FILE = "manifest.json"
ENTRY_SUFFIX = ".npz"
NUM_PANORAMAS = 6
"""(current, previous) x (front, rear), then the future frame's (front, rear)."""

ARRAY_KEYS = (
  "status",
  "ego_motion",
  "trajectory",
  "has_trajectory",
  "has_future",
  "agent_states",
  "agent_labels",
)


class CacheError(NavsimDataError):
  """A feature cache is missing, incomplete or corrupt."""


class CacheSettingsError(CacheError):
  """A feature cache was built with other feature settings than the ones asked for."""


# ---------------------------------------------------------------------------------------------
# Entries


def encode_entry(features: Mapping[str, Any], settings: FeatureSettings) -> dict[str, np.ndarray]:
  """Features of one token -> the arrays of its cache entry (panoramas JPEG-encoded).

  Args:
    features: `compute_features` output.
    settings: gives the JPEG quality.

  Returns:
    Arrays for `np.savez`.
  """
  images = np.asarray(features["images"])
  future = np.asarray(features["future_images"])
  entry = {
    "token": np.asarray(str(features["token"])),
    "bev_labels": np.asarray(features["bev_labels"], dtype=np.uint8),
  }
  if settings.perception == "bev_raster":
    entry["raster"] = np.packbits(images, axis=-1)
    entry["future_raster"] = np.packbits(future, axis=-1)
    entry["raster_channels"] = np.asarray(images.shape[-1], np.int64)
  else:
    panoramas = [images[f, v] for f in range(images.shape[0]) for v in range(images.shape[1])]
    blobs = [_encode_jpeg(p, settings.jpeg_quality) for p in panoramas]
    has_future = bool(features["has_future"])
    blobs += [_encode_jpeg(p, settings.jpeg_quality) if has_future else b"" for p in future]
    entry["jpeg_data"] = np.frombuffer(b"".join(blobs), dtype=np.uint8)
    entry["jpeg_offsets"] = np.cumsum([0] + [len(b) for b in blobs]).astype(np.int64)
  for key in ARRAY_KEYS:
    entry[key] = np.asarray(features[key])
  return entry


def _encode_jpeg(image: np.ndarray, quality: int) -> bytes:
  buffer = io.BytesIO()
  Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
  return buffer.getvalue()


def _decode_jpeg(blob: np.ndarray) -> np.ndarray:
  with Image.open(io.BytesIO(blob.tobytes())) as image:
    return np.asarray(image.convert("RGB"))


def decode_entry(entry: Mapping[str, np.ndarray], image_size: tuple[int, int]) -> dict:
  """A cache entry -> the features the model reads.

  Args:
    entry: arrays of one entry (`load_entry`).
    image_size: (H, W) of the panoramas (for the zero future frame when there is none).

  Returns:
    Dict: `token` str; `images` (2, 2, H, W, 3) uint8; `future_images` (2, H, W, 3) uint8
    (zeros without a future frame); `bev_labels` (Hb, Wb) int32; the other `ARRAY_KEYS` as
    stored. A raster entry gives `images` (1, 1, Hr, Wr, C) and `future_images` (1, Hr, Wr, C).
  """
  if "raster" in entry:
    c = int(entry["raster_channels"])
    out = {
      "token": str(entry["token"]),
      "images": np.unpackbits(entry["raster"], axis=-1, count=c),
      "future_images": np.unpackbits(entry["future_raster"], axis=-1, count=c),
      "bev_labels": entry["bev_labels"].astype(np.int32),
    }
    for key in ARRAY_KEYS:
      out[key] = entry[key]
    return out
  data, offsets = entry["jpeg_data"], entry["jpeg_offsets"]
  panoramas = [
    _decode_jpeg(data[offsets[k] : offsets[k + 1]]) if offsets[k + 1] > offsets[k] else None
    for k in range(NUM_PANORAMAS)
  ]
  h, w = image_size
  future = [p if p is not None else np.zeros((h, w, 3), np.uint8) for p in panoramas[4:]]
  out = {
    "token": str(entry["token"]),
    "images": np.stack(panoramas[:4]).reshape(2, 2, *panoramas[0].shape),
    "future_images": np.stack(future),
    "bev_labels": entry["bev_labels"].astype(np.int32),
  }
  for key in ARRAY_KEYS:
    out[key] = entry[key]
  return out


def load_entry(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """Reads the arrays of one entry file.

  Raises:
    CacheError: the file is missing or not a readable entry.
  """
  try:
    with np.load(path, allow_pickle=False) as npz:
      return {key: npz[key] for key in npz.files}
  except FileNotFoundError:
    raise CacheError(
      f"cache entry {path} does not exist: the cache folder changed after its manifest was "
      "written; run `python -m drivefuture_jax.runs.cache` again to rebuild missing entries"
    ) from None
  except (OSError, ValueError, EOFError) as e:
    raise CacheError(
      f"cache entry {path} is not readable ({e}): delete it and run the cache build again"
    ) from e


def _write_atomic(path: Path, payload: bytes) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  with open(tmp, "wb") as f:
    f.write(payload)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def write_entry(path: Path, entry: Mapping[str, np.ndarray]) -> int:
  """Writes one entry atomically (temporary file, then rename); returns its size in bytes."""
  buffer = io.BytesIO()
  np.savez(buffer, **entry)
  payload = buffer.getvalue()
  _write_atomic(path, payload)
  return len(payload)


def _write_json(path: Path, data: Any) -> None:
  _write_atomic(path, json.dumps(data, indent=1, sort_keys=True).encode())


def _read_json(path: Path) -> Any:
  try:
    return json.loads(path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise CacheError(
      f"{path} is not readable json ({e}): delete the cache folder and rebuild it"
    ) from e


# ---------------------------------------------------------------------------------------------
# Settings check


def _settings_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
  keys = sorted(set(old) | set(new))
  diffs = [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]
  return "; ".join(diffs) or "none"


def check_settings(cache_dir: Path, settings: FeatureSettings) -> None:
  """Refuses a cache folder whose `settings.json` names other feature settings.

  Raises:
    CacheSettingsError: naming the cache, the differing fields and what to do.
  """
  path = cache_dir / SETTINGS_FILE
  stored = _read_json(path)
  want = settings.content_hash()
  if stored.get("format_version") != CACHE_FORMAT_VERSION or stored.get("settings_hash") != want:
    raise CacheSettingsError(
      f"feature cache {cache_dir} was built with other feature settings (hash "
      f"{str(stored.get('settings_hash'))[:12]}, format {stored.get('format_version')}; asked "
      f"for {want[:12]}, format {CACHE_FORMAT_VERSION}; differences: "
      f"{_settings_diff(stored.get('settings', {}), settings.to_dict())}). Point --cache-dir "
      "(config data.cache_dir) at another folder, or delete this one to rebuild it"
    )


def default_cache_dir(settings: FeatureSettings, paths: NavsimPaths | None = None) -> Path:
  """`$NAVSIM_EXP_ROOT/training_cache/drivefuture_<hash[:10]>`: one folder per settings."""
  paths = NavsimPaths.from_env() if paths is None else paths
  return paths.training_cache() / f"drivefuture_{settings.content_hash()[:10]}"


# ---------------------------------------------------------------------------------------------
# Reading


class FeatureCache:
  """A built feature cache, read token by token.

  Args:
    cache_dir: the cache folder.
    split: only the tokens cached for this split (by name); None for every cached token.
    settings: when given, the cache must have been built with exactly these settings.

  Raises:
    CacheError: the folder is not a complete cache (or lacks the split).
    CacheSettingsError: `settings` differ from the cache's.
  """

  def __init__(
    self,
    cache_dir: str | os.PathLike,
    split: str | None = None,
    settings: FeatureSettings | None = None,
  ):
    self.cache_dir = Path(cache_dir)
    self.split = split
    if not (self.cache_dir / SETTINGS_FILE).is_file():
      raise CacheError(
        f"{self.cache_dir} is not a feature cache (no {SETTINGS_FILE}): build it with "
        "`python -m drivefuture_jax.runs.cache --split NAME --config CONFIG --cache-dir DIR`"
      )
    stored = _read_json(self.cache_dir / SETTINGS_FILE)
    self.settings = FeatureSettings.from_dict(stored["settings"])
    if settings is not None:
      check_settings(self.cache_dir, settings)
    elif stored.get("settings_hash") != self.settings.content_hash():
      raise CacheSettingsError(
        f"feature cache {self.cache_dir} was written by another version of the feature code "
        f"(settings hash {stored.get('settings_hash')}); rebuild it into a new folder"
      )
    manifest_path = self.cache_dir / MANIFEST_FILE
    if not manifest_path.is_file():
      raise CacheError(
        f"feature cache {self.cache_dir} has no {MANIFEST_FILE}: its build did not finish; run "
        "the build again (cached tokens are kept)"
      )
    manifest = _read_json(manifest_path)
    self._logs: dict[str, str] = dict(manifest.get("entries", {}))
    self.splits: dict[str, Any] = dict(manifest.get("splits", {}))
    if split is None:
      self.tokens: list[str] = sorted(self._logs)
      self.skipped: dict[str, str] = {
        t: r for s in self.splits.values() for t, r in s.get("skipped", {}).items()
      }
    else:
      if split not in self.splits:
        raise CacheError(
          f"feature cache {self.cache_dir} holds no finished build of split {split!r} (it has "
          f"{sorted(self.splits)}): build it with --split {split} --cache-dir {self.cache_dir}"
        )
      self.tokens = list(self.splits[split]["tokens"])
      self.skipped = dict(self.splits[split].get("skipped", {}))
    self._index = {t: i for i, t in enumerate(self.tokens)}

  def __len__(self) -> int:
    return len(self.tokens)

  def __contains__(self, token: str) -> bool:
    return token in self._index

  def path(self, token: str) -> Path:
    """The entry file of `token`.

    Raises:
      KeyError: the token is not in this cache (or split).
    """
    if token not in self._index:
      raise KeyError(
        f"token {token!r} is not in feature cache {self.cache_dir} ({len(self)} tokens"
        + (f"; it was skipped: {self.skipped[token]}" if token in self.skipped else "")
        + ")"
      )
    return self.cache_dir / self._logs[token] / f"{token}{ENTRY_SUFFIX}"

  def relative_paths(self) -> list[str]:
    """Entry paths relative to `cache_dir`, in `tokens` order."""
    return [f"{self._logs[t]}/{t}{ENTRY_SUFFIX}" for t in self.tokens]

  def load_encoded(self, token: str) -> dict[str, np.ndarray]:
    """The stored arrays of `token` (panoramas still JPEG-encoded)."""
    return load_entry(self.path(token))

  def __getitem__(self, token: str) -> dict:
    """The decoded features of `token` (see `decode_entry`)."""
    return decode_entry(self.load_encoded(token), self.settings.image_size)

  def entry_bytes(self) -> int:
    """Total size of this cache's (or split's) entry files."""
    return sum(self.path(t).stat().st_size for t in self.tokens)


# ---------------------------------------------------------------------------------------------
# Building


@dataclasses.dataclass
class CacheReport:
  """What a cache build did.

  Attributes:
    split: split name.
    cache_dir: the cache folder.
    settings_hash: content hash of the feature settings.
    tokens: tokens of the split.
    built: entries computed in this build.
    reused: entries found from an earlier (possibly interrupted) build.
    skipped: token -> reason, for tokens whose camera images are missing or broken.
    seconds: wall time of the build (scene filtering included).
    build_seconds: wall time of computing and writing the entries.
    tokens_per_s: `built / build_seconds`.
    bytes_per_token: mean entry size of the split's cached tokens.
  """

  split: str
  cache_dir: Path
  settings_hash: str
  tokens: int = 0
  built: int = 0
  reused: int = 0
  skipped: dict[str, str] = dataclasses.field(default_factory=dict)
  seconds: float = 0.0
  build_seconds: float = 0.0
  tokens_per_s: float = 0.0
  bytes_per_token: float = 0.0

  def summary(self) -> str:
    """A few lines for the console."""
    lines = [
      f"feature cache {self.cache_dir} (settings {self.settings_hash[:10]}), split {self.split}",
      f"  {self.tokens} tokens: {self.built} built, {self.reused} already cached, "
      f"{len(self.skipped)} skipped (missing sensor files)",
      f"  {self.tokens_per_s:.2f} tokens/s over {self.build_seconds:.1f} s "
      f"({self.seconds:.1f} s in all), {self.bytes_per_token / 1024:.1f} KiB/token",
    ]
    for token, reason in list(self.skipped.items())[:5]:
      lines.append(f"  skipped {token}: {reason}")
    if len(self.skipped) > 5:
      lines.append(f"  ... {len(self.skipped) - 5} more skipped tokens listed in the manifest")
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class _WorkerContext:
  settings: FeatureSettings
  scene_filter: Any
  sensor_root: Path | None
  synthetic_sensor_root: Path | None
  maps_root: Path
  cache_dir: Path


_CONTEXT: _WorkerContext | None = None


def _init_worker(context: _WorkerContext) -> None:
  global _CONTEXT
  _CONTEXT = context


def _build_one(task: tuple[str, str, Any]) -> tuple[str, str, str | None, int]:
  """Computes and writes one entry in a worker: (token, log, skip reason or None, bytes)."""
  token, log_name, source = task
  ctx = _CONTEXT
  if isinstance(source, SceneWindow):
    scene = scene_from_window(source, ctx.scene_filter, ctx.sensor_root)
  else:
    scene = load_synthetic_scene(source, ctx.synthetic_sensor_root)
  try:
    nuplan_map = maps.get_map(scene.metadata.map_name, ctx.maps_root)
    features = compute_features(scene, nuplan_map, ctx.settings)
  except SensorFileError as e:
    return token, log_name, str(e), 0
  except NavsimDataError as e:
    raise type(e)(f"token {token} (log {log_name}): {e}") from e
  path = ctx.cache_dir / log_name / f"{token}{ENTRY_SUFFIX}"
  return token, log_name, None, write_entry(path, encode_entry(features, ctx.settings))


def _existing_entries(cache_dir: Path) -> dict[str, str]:
  """Token -> log of every complete entry file; stale temporary files are removed."""
  found = {}
  for log_dir in cache_dir.iterdir():
    if not log_dir.is_dir():
      continue
    for path in log_dir.iterdir():
      if path.name.startswith(".") and ".tmp-" in path.name:
        path.unlink(missing_ok=True)
      elif path.suffix == ENTRY_SUFFIX:
        found[path.stem] = log_dir.name
  return found


def build_cache(
  split: str | Split,
  settings: FeatureSettings,
  cache_dir: str | os.PathLike | None = None,
  workers: int = 0,
  *,
  paths: NavsimPaths | None = None,
  tokens: Iterable[str] | None = None,
  progress: bool = True,
) -> CacheReport:
  """Builds (or completes) the feature cache of a split.

  Args:
    split: a split name or path (`resolve_split`) or a resolved `Split`.
    settings: what the cache holds (`drivefuture_jax.runs.build.feature_settings` of a config).
    cache_dir: the cache folder; default `default_cache_dir(settings)`.
    workers: worker processes; 0 computes in this process.
    paths: data roots (default: environment).
    tokens: build only these tokens of the split (the manifest then lists only those).
    progress: show a progress bar (`drivefuture_jax.progress`).

  Returns:
    The report (also printed by the command line).

  Raises:
    CacheSettingsError: `cache_dir` holds a cache of other settings.
    NavsimDataError: a log, map or split is broken (missing camera images only skip tokens).
  """
  t_start = time.perf_counter()
  if not isinstance(settings, FeatureSettings):
    raise TypeError(f"build_cache needs FeatureSettings, got {type(settings).__name__}")
  paths = NavsimPaths.from_env() if paths is None else paths
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  cache_dir = Path(cache_dir) if cache_dir else default_cache_dir(settings, paths)
  cache_dir.mkdir(parents=True, exist_ok=True)
  if (cache_dir / SETTINGS_FILE).is_file():
    check_settings(cache_dir, settings)
  else:
    _write_json(
      cache_dir / SETTINGS_FILE,
      {
        "format_version": CACHE_FORMAT_VERSION,
        "settings_hash": settings.content_hash(),
        "settings": settings.to_dict(),
      },
    )
  loader = split.scene_loader(paths)
  wanted = list(loader.tokens)
  if tokens is not None:
    subset = set(tokens)
    unknown = subset - set(wanted)
    if unknown:
      raise NavsimDataError(
        f"tokens {sorted(unknown)[:3]} are not scenes of split {split.name} "
        f"({loader.report.summary()})"
      )
    wanted = [t for t in wanted if t in subset]
  manifest_path = cache_dir / MANIFEST_FILE
  manifest = _read_json(manifest_path) if manifest_path.is_file() else {}
  entries: dict[str, str] = dict(manifest.get("entries", {}))
  existing = _existing_entries(cache_dir)
  entries = {t: log for t, log in entries.items() if t in existing} | existing
  tasks = []
  for token in wanted:
    if token in entries:
      continue
    if token in loader.windows:
      window = loader.windows[token]
      log_name = str(window.frames[0].get("log_name", window.log_path.stem))
      tasks.append((token, log_name, window))
    else:
      path = loader.synthetic_paths[token]
      tasks.append((token, _synthetic_log(path), path))
  report = CacheReport(split.name, cache_dir, settings.content_hash(), tokens=len(wanted))
  report.reused = sum(t in entries for t in wanted)
  context = _WorkerContext(
    settings,
    loader.scene_filter,
    loader.sensor_root,
    loader.synthetic_sensor_root,
    paths.require_maps(),
    cache_dir,
  )
  t_build = time.perf_counter()
  try:
    for token, log_name, reason, _ in _run(tasks, context, workers, progress):
      if reason is None:
        entries[token] = log_name
        report.built += 1
      else:
        report.skipped[token] = reason
  finally:
    report.build_seconds = time.perf_counter() - t_build
    _write_manifest(manifest_path, manifest, entries, split.name, wanted, report.skipped)
  cached = [t for t in wanted if t in entries]
  sizes = [(cache_dir / entries[t] / f"{t}{ENTRY_SUFFIX}").stat().st_size for t in cached]
  report.bytes_per_token = float(np.mean(sizes)) if sizes else 0.0
  report.tokens_per_s = report.built / report.build_seconds if report.build_seconds > 0 else 0.0
  report.seconds = time.perf_counter() - t_start
  return report


def _synthetic_log(path: Path) -> str:
  return load_synthetic_scene_metadata(path).log_name


def _write_manifest(path, manifest, entries, split_name, wanted, skipped) -> None:
  """Records every complete entry; the split's token list only once every token is done."""
  splits = dict(manifest.get("splits", {}))
  done = all(t in entries or t in skipped for t in wanted)
  if done:
    splits[split_name] = {
      "tokens": [t for t in wanted if t in entries],
      "skipped": {t: skipped[t] for t in wanted if t in skipped},
    }
  _write_json(path, {"format_version": CACHE_FORMAT_VERSION, "entries": entries, "splits": splits})


def _run(tasks: Sequence, context: _WorkerContext, workers: int, progress: bool):
  bar = progress_bar(total=len(tasks), unit="token", desc="feature cache", disable=not progress)
  try:
    if workers <= 0:
      _init_worker(context)
      for task in tasks:
        yield _build_one(task)
        bar.update(1)
      return
    # Spawned workers: the parent may hold JAX or threads, which do not survive a fork.
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(context,)) as pool:
      for result in pool.imap_unordered(_build_one, tasks, chunksize=4):
        yield result
        bar.update(1)
  finally:
    bar.close()
