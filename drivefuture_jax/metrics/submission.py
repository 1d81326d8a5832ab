"""NAVSIM leaderboard `submission.pkl` writer (v1 navtest and v2 two-stage formats).

The values of the prediction dicts must unpickle as `navsim.common.dataclasses.Trajectory`
holding a nuPlan `TrajectorySampling`. When NAVSIM is installed its classes are used; otherwise
classes with the same module paths, names and instance attributes are registered only while
pickling, so that NAVSIM's tooling loads the file as its own objects.

Shapes: poses (8, 3) local rear-axle (x, y, heading) at 0.5 s, float32.

The file loads under numpy 1.x and 2.x alike (NAVSIM pins numpy 1.x): it is written with
`pickles.numpy1_pickle`, which names numpy's array reconstruction `numpy.core.multiarray` (as
numpy 1 pickles do, and numpy 2 still reads quietly) instead of numpy 2's `numpy._core`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import pickle
import sys
import types
from collections.abc import Mapping

import numpy as np

from drivefuture_jax.data.pickles import numpy1_pickle

_TRAJ_MODULE = "navsim.common.dataclasses"
_SAMPLING_MODULE = "nuplan.planning.simulation.trajectory.trajectory_sampling"
TEAM_FIELDS = ("team_name", "authors", "email", "institution", "country / region")


def _make_standins():
  @dataclasses.dataclass
  class TrajectorySampling:
    num_poses: int
    time_horizon: float
    interval_length: float

  @dataclasses.dataclass
  class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling

  TrajectorySampling.__module__ = _SAMPLING_MODULE
  TrajectorySampling.__qualname__ = "TrajectorySampling"
  Trajectory.__module__ = _TRAJ_MODULE
  Trajectory.__qualname__ = "Trajectory"
  return Trajectory, TrajectorySampling


@contextlib.contextmanager
def _trajectory_classes():
  """Yields (Trajectory, TrajectorySampling) classes importable under NAVSIM's module paths."""
  try:
    traj = importlib.import_module(_TRAJ_MODULE).Trajectory
    samp = importlib.import_module(_SAMPLING_MODULE).TrajectorySampling
    yield traj, samp, True
    return
  except ImportError:
    pass
  traj, samp = _make_standins()
  added = []
  for name, cls in ((_TRAJ_MODULE, traj), (_SAMPLING_MODULE, samp)):
    parts = name.split(".")
    for i in range(1, len(parts) + 1):
      mod = ".".join(parts[:i])
      if mod not in sys.modules:
        sys.modules[mod] = types.ModuleType(mod)
        added.append(mod)
    setattr(sys.modules[name], cls.__qualname__, cls)
  try:
    yield traj, samp, False
  finally:
    for mod in reversed(added):
      del sys.modules[mod]


def _trajectories(preds: Mapping[str, np.ndarray], traj_cls, samp_cls, real: bool):
  out = {}
  for token, poses in preds.items():
    poses = np.asarray(poses, dtype=np.float32)
    if poses.shape != (8, 3):
      raise ValueError(f"token {token}: poses must be (8, 3) (x, y, heading), got {poses.shape}")
    if real:
      sampling = samp_cls(time_horizon=4.0, interval_length=0.5)
    else:
      sampling = samp_cls(num_poses=8, time_horizon=4.0, interval_length=0.5)
    out[token] = traj_cls(poses=poses, trajectory_sampling=sampling)
  return out


def write_submission(
  path: str | os.PathLike,
  *,
  team: Mapping[str, str],
  predictions=None,
  first_stage_predictions=None,
  second_stage_predictions=None,
) -> None:
  """Writes submission.pkl.

  Args:
    path: output file (the leaderboard requires the name submission.pkl).
    team: the TEAM_FIELDS entries.
    predictions: v1 format, {token: poses (8, 3)} or a list of such dicts (several seeds).
    first_stage_predictions, second_stage_predictions: v2 two-stage format, one dict each.
  """
  missing = [k for k in TEAM_FIELDS if k not in team]
  if missing:
    raise ValueError(f"team information lacks {missing}")
  v1 = predictions is not None
  v2 = first_stage_predictions is not None or second_stage_predictions is not None
  if v1 == v2:
    raise ValueError("give either predictions (v1) or first/second_stage_predictions (v2)")
  with _trajectory_classes() as (traj, samp, real):
    sub = {k: team[k] for k in TEAM_FIELDS}
    if v1:
      seeds = predictions if isinstance(predictions, list) else [predictions]
      sub["predictions"] = [_trajectories(p, traj, samp, real) for p in seeds]
    else:
      if first_stage_predictions is None or second_stage_predictions is None:
        raise ValueError("v2 submissions need both first and second stage predictions")
      sub["first_stage_predictions"] = [_trajectories(first_stage_predictions, traj, samp, real)]
      sub["second_stage_predictions"] = [_trajectories(second_stage_predictions, traj, samp, real)]
    data = numpy1_pickle(sub)
  with open(path, "wb") as f:
    f.write(data)


def read_submission_poses(path: str | os.PathLike) -> dict:
  """Loads a submission.pkl without NAVSIM: {key: [{token: poses (8, 3)}]} for its prediction
  lists (stand-in classes are used when NAVSIM is absent)."""
  with _trajectory_classes():
    with open(path, "rb") as f:
      sub = pickle.load(f)
  out = {}
  for key in ("predictions", "first_stage_predictions", "second_stage_predictions"):
    if key in sub:
      out[key] = [{t: np.asarray(v.poses) for t, v in d.items()} for d in sub[key]]
  return out
