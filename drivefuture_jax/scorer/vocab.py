"""The scorer's trajectory vocabulary: k-means centres of a split's human trajectories.

GTRS-Dense scores a fixed vocabulary of trajectories (16,384 when training, 8,192 at inference),
the k-means (k-means++ initialisation) centres of training-split human trajectories, each 40
poses (x, y, heading) at 10 Hz over 4 s in the ego frame, clustered as flat 120-vectors.

NAVSIM's logs (OpenScene) hold frames at 2 Hz, so a scene's 10 Hz trajectory is its 8 future
poses resampled as GTRS resamples 2 Hz trajectories (`select.interpolate_to_10hz`: linear in
time from the ego at t = 0). Averages of such trajectories are again piecewise linear between the
2 Hz knots (away from headings that wrap at +-pi), so the centres lose nothing when they are
scored at their 2 Hz poses; `Vocabulary.knot_residual` records how far they are from that.

Command line (writes an .npz with the centres and their metadata):

```
python -m drivefuture_jax.scorer.vocab --split navtrain --size 16384 --out vocab_16384.npz
```

Shapes by name: S source trajectories, V vocabulary entries, D = 120 flattened coordinates.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drivefuture_jax.data.cache import FeatureCache
from drivefuture_jax.data.errors import NavsimDataError
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import Split, resolve_split
from drivefuture_jax.progress import progress_bar
from drivefuture_jax.scorer.select import interpolate_to_10hz, to_2hz

VOCAB_FORMAT = 1
NUM_POSES_2HZ = 8
NUM_POSES_10HZ = 40


class VocabularyError(NavsimDataError):
  """A vocabulary cannot be built from the given trajectories, or its file is unusable."""


@dataclasses.dataclass(frozen=True)
class Vocabulary:
  """A trajectory vocabulary and where it came from.

  Attributes:
    poses: (V, 40, 3) float32 (x, y, heading) at 0.1 s, ..., 4.0 s in the ego frame.
    split: the split whose human trajectories were clustered.
    seed: the k-means seed.
    num_source: S, trajectories clustered.
    inertia: k-means objective (sum of squared distances to the nearest centre).
    iterations: Lloyd iterations run.
  """

  poses: np.ndarray
  split: str
  seed: int
  num_source: int
  inertia: float = float("nan")
  iterations: int = 0

  def __post_init__(self):
    poses = np.asarray(self.poses, np.float32)
    if poses.ndim != 3 or poses.shape[1:] != (NUM_POSES_10HZ, 3) or len(poses) == 0:
      raise VocabularyError(
        f"a vocabulary holds (V, {NUM_POSES_10HZ}, 3) poses with V >= 1, got {poses.shape}"
      )
    if not np.all(np.isfinite(poses)):
      raise VocabularyError("vocabulary poses must be finite")
    object.__setattr__(self, "poses", poses)

  @property
  def size(self) -> int:
    """V."""
    return int(self.poses.shape[0])

  @property
  def poses_2hz(self) -> np.ndarray:
    """(V, 8, 3) poses at 0.5 s, ..., 4.0 s (what the PDM scorer and the imitation loss read)."""
    return to_2hz(self.poses)

  @property
  def knot_residual(self) -> float:
    """Largest |pose - its 2 Hz knots resampled| (metres or radians); 0 for piecewise-linear."""
    resampled = interpolate_to_10hz(self.poses_2hz.astype(np.float64))
    diff = np.abs(self.poses.astype(np.float64) - resampled)
    diff[..., 2] = np.abs(np.angle(np.exp(1j * (self.poses[..., 2] - resampled[..., 2]))))
    return float(diff.max())

  def content_hash(self) -> str:
    """sha256 (hex) of the poses: names the targets built for this vocabulary."""
    return hashlib.sha256(np.ascontiguousarray(self.poses).tobytes()).hexdigest()

  def metadata(self) -> dict[str, Any]:
    return {
      "split": self.split,
      "seed": self.seed,
      "size": self.size,
      "num_source": self.num_source,
      "inertia": self.inertia,
      "iterations": self.iterations,
    }


# ---------------------------------------------------------------------------------------------
# Source trajectories


def human_trajectories(
  split: str | Split,
  *,
  paths: NavsimPaths | None = None,
  max_scenes: int | None = None,
  progress: bool = False,
) -> np.ndarray:
  """The 10 Hz human future trajectories of a split's (stage-one) scenes, from its logs.

  Args:
    split: split name or YAML path, or a resolved `Split`.
    paths: data roots (default: environment).
    max_scenes: only the first this many scenes.
    progress: show a progress bar.

  Returns:
    (S, 40, 3) float64; scenes with fewer than 8 future frames are left out.

  Raises:
    VocabularyError: no scene of the split has 8 future frames.
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  split = split if isinstance(split, Split) else resolve_split(split, paths)
  loader = split.scene_loader(paths, sensors=False)
  out = []
  tokens = loader.tokens_stage_one[:max_scenes]
  for token in progress_bar(tokens, desc=f"trajectories {split.name}", disable=not progress):
    scene = loader.get_scene(token)
    if len(scene.frames) - scene.metadata.num_history_frames >= NUM_POSES_2HZ:
      out.append(scene.future_trajectory(NUM_POSES_2HZ))
  if not out:
    raise VocabularyError(
      f"split {split.name} has no scene with {NUM_POSES_2HZ} future frames "
      f"({loader.report.summary()}): build the vocabulary from a training split"
    )
  return interpolate_to_10hz(np.stack(out).astype(np.float64))


def trajectories_from_cache(cache: Any, *, progress: bool = False) -> np.ndarray:
  """The 10 Hz human trajectories of a feature cache's entries (reads no images).

  Args:
    cache: a `data.cache.FeatureCache`.
    progress: show a progress bar.

  Returns:
    (S, 40, 3) float64 of the entries that have a full trajectory.
  """
  out = []
  for token in progress_bar(cache.tokens, desc="trajectories (cache)", disable=not progress):
    try:
      with np.load(cache.path(token), allow_pickle=False) as npz:
        if bool(npz["has_trajectory"]):
          out.append(npz["trajectory"][:NUM_POSES_2HZ])
    except (OSError, KeyError, ValueError) as e:
      raise VocabularyError(
        f"feature cache entry {cache.path(token)} has no readable trajectory ({e}): rebuild it "
        "with `python -m drivefuture_jax.runs.cache`"
      ) from e
  if not out:
    raise VocabularyError(f"feature cache {cache.cache_dir} holds no entry with a trajectory")
  return interpolate_to_10hz(np.stack(out).astype(np.float64))


# ---------------------------------------------------------------------------------------------
# k-means


@dataclasses.dataclass(frozen=True)
class KMeansResult:
  """Centres (k, D), assignment (S,) of each point, inertia, Lloyd iterations run."""

  centres: np.ndarray
  assignment: np.ndarray
  inertia: float
  iterations: int


def _nearest(x: np.ndarray, x32: np.ndarray, x_sq32: np.ndarray, centres: np.ndarray, chunk: int):
  """(index, squared distance) of each point's nearest centre, in chunks of `chunk` points.

  The search runs in float32 (one sgemm per chunk, twice the speed of float64; a near tie may
  go either way), the returned distances are exact float64.
  """
  c32 = centres.astype(np.float32)
  c_sq = np.einsum("kd,kd->k", c32, c32)
  index = np.empty(len(x), np.int64)
  for start in range(0, len(x), chunk):
    block = slice(start, start + chunk)
    d = x_sq32[block, None] - 2.0 * (x32[block] @ c32.T) + c_sq
    index[block] = np.argmin(d, axis=1)
  diff = x - centres[index]
  return index, np.einsum("sd,sd->s", diff, diff)


def kmeans_plusplus(
  x: np.ndarray, k: int, rng: np.random.Generator, *, progress: bool = False
) -> np.ndarray:
  """k-means++ seeding (Arthur and Vassilvitskii): each centre drawn with probability D(x)^2.

  Args:
    x: (S, D) points.
    k: centres to draw.
    rng: the generator (the seed makes the draw reproducible).
    progress: show a progress bar.

  Returns:
    (k, D) centres, rows of `x`.
  """
  x_sq = np.einsum("sd,sd->s", x, x)
  chosen = np.empty(k, np.int64)
  chosen[0] = rng.integers(len(x))
  d2 = np.maximum(x_sq - 2.0 * (x @ x[chosen[0]]) + x_sq[chosen[0]], 0.0)
  bar = progress_bar(total=k, desc="k-means++", disable=not progress, initial=1)
  for i in range(1, k):
    total = d2.sum()
    if not total > 0:
      raise VocabularyError(
        f"only {i} distinct trajectories among {len(x)}, fewer than the {k} centres asked for: "
        "ask for a smaller --size or cluster a larger split"
      )
    # Inverse-CDF draw; searchsorted on the cumulative sum is one pass, as a weighted choice.
    idx = int(np.searchsorted(np.cumsum(d2), rng.random() * total, side="right"))
    chosen[i] = min(idx, len(x) - 1)
    d2 = np.minimum(d2, np.maximum(x_sq - 2.0 * (x @ x[chosen[i]]) + x_sq[chosen[i]], 0.0))
    bar.update(1)
  bar.close()
  return x[chosen].copy()


def kmeans(
  points: np.ndarray,
  k: int,
  *,
  seed: int = 0,
  max_iters: int = 100,
  tol: float = 1e-6,
  chunk: int = 2048,
  progress: bool = False,
) -> KMeansResult:
  """Lloyd's k-means from a k-means++ seeding; reproducible for a given seed.

  Args:
    points: (S, ...) points, flattened to (S, D).
    k: number of centres (<= number of distinct points).
    seed: seed of the seeding and of the re-seeding of empty clusters.
    max_iters: most Lloyd iterations.
    tol: stop when the inertia falls by less than this fraction in an iteration.
    chunk: points per distance matrix block (memory: chunk x k floats).
    progress: progress bars for the seeding and the iterations.

  Returns:
    The centres (k, D) float64, the assignment, the inertia and the iterations run.

  Raises:
    VocabularyError: fewer points (or distinct points) than k.
  """
  x = np.asarray(points, np.float64).reshape(len(points), -1)
  if k < 1:
    raise VocabularyError(f"k-means needs k >= 1, got {k}")
  if len(x) < k:
    raise VocabularyError(
      f"{len(x)} trajectories cannot make {k} centres: ask for a smaller --size or cluster a "
      "larger split"
    )
  rng = np.random.default_rng(seed)
  centres = kmeans_plusplus(x, k, rng, progress=progress)
  x32 = x.astype(np.float32)
  x_sq32 = np.einsum("sd,sd->s", x32, x32)
  dim = x.shape[1]
  flat = (np.arange(dim)[None, :]).astype(np.int64)
  inertia, previous = np.inf, np.inf
  bar = progress_bar(total=max_iters, desc="k-means", disable=not progress)
  iterations = 0
  for _ in range(max_iters):
    iterations += 1
    assignment, dist = _nearest(x, x32, x_sq32, centres, chunk)
    inertia = float(dist.sum())
    counts = np.bincount(assignment, minlength=k)
    sums = np.bincount(
      (assignment[:, None] * dim + flat).ravel(), weights=x.ravel(), minlength=k * dim
    ).reshape(k, dim)
    empty = np.flatnonzero(counts == 0)
    centres = sums / np.maximum(counts, 1)[:, None]
    if len(empty):
      # An empty cluster takes the points farthest from their centres, one each.
      far = np.argsort(-dist, kind="stable")[: len(empty)]
      centres[empty] = x[far]
    bar.update(1)
    bar.set_postfix(inertia=f"{inertia:.4g}")
    done = previous - inertia <= tol * max(inertia, 1e-12) and not len(empty)
    previous = inertia
    if done:
      break
  bar.close()
  assignment, dist = _nearest(x, x32, x_sq32, centres, chunk)
  return KMeansResult(centres, assignment, float(dist.sum()), iterations)


def build_vocabulary(
  trajectories: np.ndarray,
  size: int,
  *,
  split: str = "",
  seed: int = 0,
  max_iters: int = 100,
  progress: bool = False,
) -> Vocabulary:
  """Clusters (S, 40, 3) trajectories into a vocabulary of `size` centres.

  Args:
    trajectories: (S, 40, 3) human trajectories at 10 Hz (`human_trajectories`).
    size: V.
    split: recorded with the vocabulary.
    seed: k-means seed.
    max_iters: most Lloyd iterations.
    progress: progress bars.

  Returns:
    The vocabulary (centres ordered as k-means leaves them).
  """
  trajectories = np.asarray(trajectories, np.float64)
  if trajectories.ndim != 3 or trajectories.shape[1:] != (NUM_POSES_10HZ, 3):
    raise VocabularyError(
      f"trajectories must be (S, {NUM_POSES_10HZ}, 3) poses at 10 Hz, got {trajectories.shape}"
    )
  result = kmeans(trajectories, size, seed=seed, max_iters=max_iters, progress=progress)
  return Vocabulary(
    poses=result.centres.reshape(size, NUM_POSES_10HZ, 3),
    split=split,
    seed=seed,
    num_source=len(trajectories),
    inertia=result.inertia,
    iterations=result.iterations,
  )


# ---------------------------------------------------------------------------------------------
# Files


def save_vocabulary(vocabulary: Vocabulary, path: str | os.PathLike) -> Path:
  """Writes the vocabulary as .npz (`poses` and the metadata), atomically."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  meta = vocabulary.metadata()
  tmp = path.with_name(path.name + ".tmp.npz")
  np.savez(
    tmp,
    format=np.asarray(VOCAB_FORMAT),
    poses=vocabulary.poses,
    split=np.asarray(meta["split"]),
    seed=np.asarray(meta["seed"]),
    size=np.asarray(meta["size"]),
    num_source=np.asarray(meta["num_source"]),
    inertia=np.asarray(meta["inertia"]),
    iterations=np.asarray(meta["iterations"]),
  )
  os.replace(tmp, path)
  return path


def load_vocabulary(path: str | os.PathLike) -> Vocabulary:
  """Reads a vocabulary written by `save_vocabulary`.

  Raises:
    VocabularyError: the file is missing or is not a vocabulary of this format.
  """
  path = Path(path)
  fix = "write it with `python -m drivefuture_jax.scorer.vocab --split NAME --size K --out FILE`"
  if not path.is_file():
    raise VocabularyError(f"vocabulary file {path} does not exist: {fix}")
  try:
    with np.load(path, allow_pickle=False) as f:
      values = {k: f[k] for k in f.files}
    found = int(values.get("format", -1))
    if found != VOCAB_FORMAT:
      raise VocabularyError(
        f"vocabulary file {path} has format {found}, this version reads {VOCAB_FORMAT}: {fix}"
      )
    vocab = Vocabulary(
      poses=values["poses"],
      split=str(values["split"]),
      seed=int(values["seed"]),
      num_source=int(values["num_source"]),
      inertia=float(values["inertia"]),
      iterations=int(values["iterations"]),
    )
  except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
    if isinstance(e, VocabularyError):
      raise
    raise VocabularyError(
      f"vocabulary file {path} is unreadable ({type(e).__name__}: {e}): {fix}"
    ) from e
  if vocab.size != int(values["size"]):
    raise VocabularyError(
      f"vocabulary file {path} says size {int(values['size'])} but holds "
      f"{vocab.size} trajectories: {fix}"
    )
  return vocab


def main(argv: Sequence[str] | None = None) -> int:
  """`python -m drivefuture_jax.scorer.vocab --split NAME --size K --out FILE`; exit status."""
  parser = argparse.ArgumentParser(
    prog="python -m drivefuture_jax.scorer.vocab", description=__doc__
  )
  parser.add_argument("--split", required=True, help="split name or split YAML path")
  parser.add_argument("--size", required=True, type=int, help="vocabulary entries V")
  parser.add_argument("--out", required=True, type=Path, help=".npz file to write")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--max-iters", type=int, default=100)
  parser.add_argument("--max-scenes", type=int, default=None)
  parser.add_argument(
    "--cache-dir", default=None, help="read the trajectories from this feature cache, not the logs"
  )
  args = parser.parse_args(argv)
  if args.size < 1:
    parser.error(f"--size must be at least 1, got {args.size}")
  try:
    if args.cache_dir:
      cache = FeatureCache(args.cache_dir, split=Path(args.split).stem)
      trajectories = trajectories_from_cache(cache, progress=True)[: args.max_scenes]
      split_name = cache.split
    else:
      split = resolve_split(args.split)
      trajectories = human_trajectories(split, max_scenes=args.max_scenes, progress=True)
      split_name = split.name
    vocab = build_vocabulary(
      trajectories,
      args.size,
      split=split_name,
      seed=args.seed,
      max_iters=args.max_iters,
      progress=True,
    )
  except NavsimDataError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  save_vocabulary(vocab, args.out)
  print(
    f"{args.out}: {vocab.size} trajectories from {vocab.num_source} of split {vocab.split} "
    f"(seed {vocab.seed}, {vocab.iterations} k-means iterations, knot residual "
    f"{vocab.knot_residual:.2g})"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
