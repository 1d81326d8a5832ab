"""The perception probe of a trained run: does its encoder see the agents?

`probe_section` encodes a split's tokens from their feature cache, the present frame with
`model.encode` (the BEV tokens of Z_t, without the status token) and the future frame with
`model.encode_future` (what the future teacher sees), reads the agents' ground truth of the same
frames from the logs and the map (`metrics.perception_probe.frame_state`), and fits the ridge
probe cross-validated by log (`metrics.perception_probe.probe_targets`). Whatever the encoder
takes as input (camera panoramas, or ground-truth rasters with `perception="bev_raster"`) comes
from the cache's `images` and `future_images`. `runs.diagnose` runs it as its part (e).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from drivefuture_jax.data import maps
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.metrics import perception_probe
from drivefuture_jax.runs import build, explore

BOOTSTRAP_SAMPLES = 1000


@functools.lru_cache(maxsize=4)
def _encode_program(graphdef: nnx.GraphDef):
  """(params, images, status, future_images) -> (present BEV tokens, future BEV tokens)."""

  @jax.jit
  def encode(params, images, status, future_images):
    model = nnx.merge(graphdef, params)
    z_t, _ = model.encode(images, status)
    future = model.encode_future(future_images)
    return z_t[:, : future.shape[1]], future  # Z_t = the BEV tokens, then the status token

  return encode


def bev_tokens(
  planner: explore.Planner, cache, tokens: Sequence[str], *, batch_size: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(present (N, Nq, D), future (N, Nq, D), has_future (N,)) BEV tokens of cached tokens."""
  encode = _encode_program(planner.graphdef)
  present, future, has_future = [], [], []
  for start in range(0, len(tokens), batch_size):
    chunk = list(tokens[start : start + batch_size])
    features = [cache[t] for t in chunk]
    features += [features[-1]] * (batch_size - len(chunk))  # one batch shape: one program
    batch = explore.stack_features(features)
    now, fut = encode(
      planner.params,
      jnp.asarray(batch["images"]),
      jnp.asarray(batch["status"]),
      jnp.asarray(batch["future_images"]),
    )
    n = len(chunk)
    present.append(np.asarray(now, np.float32)[:n])
    future.append(np.asarray(fut, np.float32)[:n])
    has_future.append(np.asarray(batch["has_future"])[:n].astype(bool))
  return np.concatenate(present), np.concatenate(future), np.concatenate(has_future)


def ground_truth(
  loader,
  tokens: Sequence[str],
  has_future: np.ndarray,
  *,
  future_offset: int,
  maps_root,
  region: perception_probe.ProbeRegion,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], list[str]]:
  """(present targets, future targets, logs): `TARGETS` columns (N,) of the current frame and
  of the frame `future_offset` later (NaN where the token has no future frame)."""
  now, later, logs = [], [], []
  for token, has in zip(tokens, has_future, strict=True):
    scene = loader.get_scene(token)
    nuplan_map = maps.get_map(scene.metadata.map_name, maps_root)
    current = scene.metadata.num_history_frames - 1
    now.append(perception_probe.frame_state(scene, current, nuplan_map, region))
    f = current + future_offset
    later.append(
      perception_probe.frame_state(scene, f, nuplan_map, region)
      if has and f < len(scene.frames)
      else dict.fromkeys(perception_probe.TARGETS, np.nan)
    )
    logs.append(scene.metadata.log_name)

  def columns(rows):
    return {k: np.array([r[k] for r in rows], np.float64) for k in perception_probe.TARGETS}

  return columns(now), columns(later), logs


def probe_section(
  planner: explore.Planner,
  cache,
  tokens: Sequence[str],
  split: str,
  *,
  batch_size: int = 8,
  seed: int = 0,
  paths: NavsimPaths | None = None,
  region: perception_probe.ProbeRegion | None = None,
) -> dict[str, Any]:
  """The probe of a run's encoder over cached tokens of a split.

  Args:
    planner: the trained run (`explore.load_trained_model`).
    cache: the split's feature cache for the run's settings.
    tokens: the tokens probed.
    split: the split's name (its logs give the ground truth).
    batch_size: scenes per encoder call.
    seed: the bootstrap's seed.
    paths: data roots (default: the environment).
    region: where agents count (default `ProbeRegion()`).

  Returns:
    {"present": {target: row}, "future": {target: row}, "region", "features" (P per token),
    "tokens", "tokens_with_future", "logs"}, rows as `perception_probe.probe_targets` gives them.
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  region = perception_probe.ProbeRegion() if region is None else region
  present, future, has_future = bev_tokens(planner, cache, tokens, batch_size=batch_size)
  loader = resolve_split(split, paths).scene_loader(paths, sensors=False)
  now, later, logs = ground_truth(
    loader,
    tokens,
    has_future,
    future_offset=build.feature_settings(planner.config).future_frame_offset,
    maps_root=paths.require_maps(),
    region=region,
  )
  kw = dict(num_samples=BOOTSTRAP_SAMPLES, seed=seed)
  return {
    "present": perception_probe.probe_targets(present, now, logs, **kw),
    "future": perception_probe.probe_targets(future, later, logs, **kw),
    "region": dataclasses.asdict(region),
    "features": int(np.prod(present.shape[1:])),
    "tokens": len(tokens),
    "tokens_with_future": int(has_future.sum()),
    "logs": len(set(logs)),
  }


def _cell(row: Mapping[str, Any]) -> str:
  if row["r2"] is None:
    return f"- ({row['tokens']}: {row['note']})"
  return (
    f"{row['r2']:.3f} [{row['low']:.3f}, {row['high']:.3f}] "
    f"({row['tokens']}; {row['varying_logs']}/{row['logs']})"
  )


def markdown_lines(result: Mapping[str, Any] | None) -> list[str]:
  """The probe's table for diagnostics.md ("Skipped." without a probe)."""
  if not result:
    return ["Skipped."]
  lines = [
    f"Ridge regression from the {result['features']} BEV-token features to each quantity of the "
    f"same frame, cross-validated by log ({result['logs']} logs, {result['tokens']} tokens, "
    f"{result['tokens_with_future']} with a future frame); R^2 [95 % interval] (tokens; logs "
    "within which the quantity varies / logs with a value).",
    "",
    "| quantity | present | future |",
    "|---|---|---|",
  ]
  for name in result["present"]:
    lines.append(f"| {name} | {_cell(result['present'][name])} | {_cell(result['future'][name])} |")
  return lines
