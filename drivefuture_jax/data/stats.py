"""Trajectory normalisation statistics of a split (design choice 4).

The planner's action is the per-step displacement of the future trajectory,
delta_k = (x_k - x_{k-1}, y_k - y_{k-1}) with (x_0, y_0) = 0, normalised as
(delta - mean) / std. Training computes them from its split's feature cache unless the config's
`data.traj_stats` names navtrain's ("navtrain") or a file; the run's config.json keeps them, and
evaluation uses the run's. `trajectory_stats` computes them from a split's logs (no images); the
command line writes them as JSON for `data.traj_stats`:

```
python -m drivefuture_jax.data.stats --split navtrain --out traj_stats.json
```

Shapes by name: S scenes, T poses.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivefuture_jax import paper
from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.progress import progress_bar


class StatsFileError(NavsimDataError):
  """A trajectory statistics file is missing or malformed."""


@dataclasses.dataclass(frozen=True)
class TrajectoryStats:
  """Per-step (dx, dy) statistics.

  Attributes:
    mean: (2,) mean displacement per step (dx, dy), metres.
    std: (2,) standard deviation per step (dx, dy), metres.
    num_scenes: scenes they were computed from.
    split: the split's name.
    num_poses: T, poses per trajectory.
  """

  mean: tuple[float, float]
  std: tuple[float, float]
  num_scenes: int
  split: str
  num_poses: int

  def to_dict(self) -> dict[str, Any]:
    return {
      "traj_mean": list(self.mean),
      "traj_std": list(self.std),
      "num_scenes": self.num_scenes,
      "split": self.split,
      "num_poses": self.num_poses,
    }


def step_displacements(trajectories: np.ndarray) -> np.ndarray:
  """(S, T, >=2) poses -> (S, T, 2) per-step displacements from the origin onwards."""
  xy = np.asarray(trajectories, np.float64)[..., :2]
  previous = np.concatenate([np.zeros_like(xy[:, :1]), xy[:, :-1]], axis=1)
  return xy - previous


def stats_from_trajectories(
  trajectories: np.ndarray, *, split: str = "", min_std: float = 1e-3
) -> TrajectoryStats:
  """Mean and std of the per-step displacements of (S, T, 3) trajectories.

  Args:
    trajectories: (S, T, 3) future poses in each scene's current frame.
    split: name recorded with the statistics.
    min_std: floor of the std (a constant axis would otherwise divide by zero).

  Returns:
    The statistics.
  """
  trajectories = np.asarray(trajectories)
  if trajectories.ndim != 3 or trajectories.shape[0] == 0:
    raise ValueError(f"need (S, T, 3) trajectories with S >= 1, got shape {trajectories.shape}")
  delta = step_displacements(trajectories).reshape(-1, 2)
  mean = delta.mean(axis=0)
  std = np.maximum(delta.std(axis=0), min_std)
  return TrajectoryStats(
    mean=(float(mean[0]), float(mean[1])),
    std=(float(std[0]), float(std[1])),
    num_scenes=int(trajectories.shape[0]),
    split=split,
    num_poses=int(trajectories.shape[1]),
  )


def trajectory_stats(
  split: str | Split,
  *,
  num_poses: int = 8,
  paths: NavsimPaths | None = None,
  max_scenes: int | None = None,
) -> TrajectoryStats:
  """Statistics of the human trajectories of a split's scenes.

  Args:
    split: split name or path, or a resolved `Split`.
    num_poses: T (scenes with fewer future frames are left out).
    paths: data roots (default: environment).
    max_scenes: use only the first this many scenes.

  Returns:
    The statistics.

  Raises:
    NavsimDataError: the split has no scene with T future frames, or its logs are broken.
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  loader = split.scene_loader(paths, sensors=False)
  trajectories = []
  for token in loader.tokens_stage_one[:max_scenes]:
    scene = loader.get_scene(token)
    if len(scene.frames) - scene.metadata.num_history_frames >= num_poses:
      trajectories.append(scene.future_trajectory(num_poses))
  if not trajectories:
    raise NavsimDataError(
      f"split {split.name} has no scene with {num_poses} future frames "
      f"({loader.report.summary()}): compute the statistics on a training split"
    )
  return stats_from_trajectories(np.stack(trajectories), split=split.name)


def write_stats(stats: TrajectoryStats, path: str | os.PathLike) -> Path:
  """Writes the statistics as JSON (`traj_mean`, `traj_std`, ...)."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(stats.to_dict(), indent=1) + "\n")
  return path


def load_stats(path: str | os.PathLike) -> TrajectoryStats:
  """Reads a statistics file written by `write_stats`.

  Raises:
    StatsFileError: the file is missing or malformed.
  """
  path = Path(path)
  try:
    data = json.loads(path.read_text())
    mean, std = data["traj_mean"], data["traj_std"]
    stats = TrajectoryStats(
      mean=(float(mean[0]), float(mean[1])),
      std=(float(std[0]), float(std[1])),
      num_scenes=int(data.get("num_scenes", 0)),
      split=str(data.get("split", "")),
      num_poses=int(data.get("num_poses", 0)),
    )
  except FileNotFoundError:
    raise StatsFileError(
      f"trajectory statistics file {path} does not exist: write it with `python -m "
      "drivefuture_jax.data.stats --split <train split> --out FILE`, or clear data.traj_stats_file"
    ) from None
  except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
    raise StatsFileError(
      f"trajectory statistics file {path} is malformed ({type(e).__name__}: {e}): write it again "
      "with `python -m drivefuture_jax.data.stats`"
    ) from e
  if min(stats.std) <= 0:
    raise StatsFileError(f"trajectory statistics file {path} has a non-positive std {stats.std}")
  return stats


NAVTRAIN = "navtrain"
"""`data.traj_stats` value that asks for navtrain's statistics (`NAVTRAIN_STATS`) by name."""

NAVTRAIN_STATS = TrajectoryStats(
  mean=paper.NAVTRAIN_TRAJ_MEAN,
  std=paper.NAVTRAIN_TRAJ_STD,
  num_scenes=0,
  split=NAVTRAIN,
  num_poses=paper.HORIZON,
)
"""navtrain's per-step (dx, dy) statistics, for a model that must match navtrain's."""


def stats_from_cache(cache: Any, *, progress: bool = False) -> TrajectoryStats:
  """Statistics of the trajectories stored in a feature cache (reads no images).

  Args:
    cache: a `data.cache.FeatureCache` (its `tokens`, `path(token)`, `split`).
    progress: show a progress bar.

  Returns:
    The statistics of the cache's (split's) entries.
  """
  if len(cache) == 0:
    raise NavsimDataError(f"feature cache {cache.cache_dir} holds no entries for trajectory stats")
  trajectories = []
  for token in progress_bar(cache.tokens, desc="trajectory stats", disable=not progress):
    try:
      with np.load(cache.path(token), allow_pickle=False) as npz:
        trajectories.append(npz["trajectory"])
    except (OSError, KeyError, ValueError) as e:
      raise NavsimDataError(
        f"feature cache entry {cache.path(token)} has no readable trajectory ({e}): rebuild it "
        "with `python -m drivefuture_jax.runs.cache`"
      ) from e
  return stats_from_trajectories(np.stack(trajectories), split=str(cache.split or ""))


def resolve_stats(source: str, cache: Any = None, *, progress: bool = False) -> TrajectoryStats:
  """The statistics a run trains with (design choice 4), from `data.traj_stats`.

  Args:
    source: "" for the training split's own (computed from `cache`), "navtrain" for navtrain's
      published numbers, or the path of a `python -m drivefuture_jax.data.stats` file.
    cache: the training split's feature cache (needed for "").
    progress: progress bar while computing.

  Returns:
    The statistics.
  """
  source = str(source or "")
  if source == NAVTRAIN:
    return NAVTRAIN_STATS
  if source:
    return load_stats(source)
  if cache is None:
    raise ValueError("data.traj_stats is empty (the training split's own): pass its feature cache")
  return stats_from_cache(cache, progress=progress)


def main(argv: Sequence[str] | None = None) -> int:
  """`python -m drivefuture_jax.data.stats --split NAME --out FILE`; returns the exit status."""
  parser = argparse.ArgumentParser(prog="python -m drivefuture_jax.data.stats", description=__doc__)
  parser.add_argument("--split", required=True, help="split name or split YAML path")
  parser.add_argument("--out", required=True, type=Path, help="JSON file to write")
  parser.add_argument("--num-poses", type=int, default=8)
  parser.add_argument("--max-scenes", type=int, default=None)
  args = parser.parse_args(argv)
  try:
    stats = trajectory_stats(args.split, num_poses=args.num_poses, max_scenes=args.max_scenes)
  except NavsimDataError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  write_stats(stats, args.out)
  print(
    f"{args.out}: traj_mean {stats.mean}, traj_std {stats.std} from {stats.num_scenes} scenes "
    f"of {stats.split}; set data.traj_stats_file={args.out}"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
