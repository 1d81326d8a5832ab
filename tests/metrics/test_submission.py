"""submission.pkl loads under numpy 1.x (NAVSIM's pin) as well as numpy 2.x.

The pickle's opcodes are read with `pickletools.genops`: every global it imports must exist in
numpy 1.x (no `numpy._core`). Setting NUMPY1_PYTHON to a Python with numpy < 2 also loads the
written files there, with stand-in NAVSIM classes on its path.
"""

import os
import pickle
import pickletools
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

from drivefuture_jax.metrics import submission
from drivefuture_jax.metrics.pdm import toy_scene

TEAM = {k: "x" for k in submission.TEAM_FIELDS}
# Modules a submission may import from, each with the same names in numpy 1.x and 2.x.
ALLOWED_MODULES = {
  "builtins",
  "copyreg",
  "numpy",
  "numpy.core.multiarray",
  "navsim.common.dataclasses",
  "nuplan.planning.simulation.trajectory.trajectory_sampling",
}
_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"}


def pickle_globals(data: bytes) -> list[tuple[str, str]]:
  """(module, name) of every GLOBAL / STACK_GLOBAL / INST of a pickle, memo references resolved.

  STACK_GLOBAL takes the two strings pushed just before it (pickle writes module and name as two
  string pushes, or memo gets of strings written earlier).
  """
  memo: dict[int, object] = {}
  pushed: list[object] = []
  out = []
  for op, arg, _ in pickletools.genops(data):
    name = op.name
    if name in ("GLOBAL", "INST"):
      out.append(tuple(arg.split(" ", 1)))
      pushed.append(None)
    elif name == "STACK_GLOBAL":
      out.append((pushed[-2], pushed[-1]))
      pushed.append(None)
    elif name in _STRING_OPS:
      pushed.append(arg)
    elif name == "MEMOIZE":
      memo[len(memo)] = pushed[-1] if pushed else None
    elif name in ("BINPUT", "LONG_BINPUT", "PUT"):
      memo[int(arg)] = pushed[-1] if pushed else None
    elif name in ("BINGET", "LONG_BINGET", "GET"):
      pushed.append(memo.get(int(arg)))
    else:
      pushed.append(None)
  return out


def _poses(seed=0):
  rng = np.random.default_rng(seed)
  return toy_scene.constant_velocity_poses(5.0) + rng.normal(size=(8, 3))


def _write_both(tmp_path):
  v1 = tmp_path / "v1" / "submission.pkl"
  v1.parent.mkdir()
  preds = {f"{i:016x}": _poses(i) for i in range(5)}
  submission.write_submission(v1, team=TEAM, predictions=[preds, preds])
  v2 = tmp_path / "v2" / "submission.pkl"
  v2.parent.mkdir()
  first = {f"{i:016x}": _poses(i) for i in range(3)}
  second = {f"{i:017x}": _poses(10 + i) for i in range(4)}
  submission.write_submission(
    v2, team=TEAM, first_stage_predictions=first, second_stage_predictions=second
  )
  return {"predictions": [preds, preds]}, v1, {"first": first, "second": second}, v2


def test_pickle_names_only_modules_numpy1_has(tmp_path):
  _, v1, _, v2 = _write_both(tmp_path)
  for path in (v1, v2):
    found = set(pickle_globals(path.read_bytes()))
    modules = {m for m, _ in found}
    assert modules <= ALLOWED_MODULES, (path, modules)
    assert not any(m.startswith("numpy._core") for m in modules), modules
    assert {n for m, n in found if m == "numpy.core.multiarray"} <= {"_reconstruct", "scalar"}
    assert ("navsim.common.dataclasses", "Trajectory") in found


def test_numpy_default_pickle_would_name_numpy_core():
  # The check above can fail: numpy 2's own reduction names numpy._core (what numpy 1.x lacks).
  modules = {m for m, _ in pickle_globals(pickle.dumps(np.zeros((8, 3), np.float32), protocol=4))}
  assert any(m.startswith("numpy._core") for m in modules), modules


def test_round_trip_here_is_exact_and_quiet(tmp_path):
  preds, v1, stages, v2 = _write_both(tmp_path)
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    got1 = submission.read_submission_poses(v1)
    got2 = submission.read_submission_poses(v2)
    with submission._trajectory_classes(), open(v1, "rb") as f:
      raw = pickle.load(f)
  assert len(got1["predictions"]) == 2
  for token, poses in preds["predictions"][0].items():
    np.testing.assert_array_equal(got1["predictions"][1][token], poses.astype(np.float32))
  for key, stage in (("first_stage_predictions", "first"), ("second_stage_predictions", "second")):
    assert sorted(got2[key][0]) == sorted(stages[stage])
    for token, poses in stages[stage].items():
      np.testing.assert_array_equal(got2[key][0][token], poses.astype(np.float32))
  traj = next(iter(raw["predictions"][0].values()))
  assert type(traj.poses) is np.ndarray and traj.poses.dtype == np.float32
  assert traj.poses.shape == (8, 3) and traj.poses.flags.writeable
  assert traj.trajectory_sampling.num_poses == 8
  assert {k: raw[k] for k in submission.TEAM_FIELDS} == TEAM


_SAMPLING_STUB = """
import dataclasses

@dataclasses.dataclass
class TrajectorySampling:
  num_poses: int = 8
  time_horizon: float = 4.0
  interval_length: float = 0.5
"""
_TRAJECTORY_STUB = """
import dataclasses

@dataclasses.dataclass
class Trajectory:
  poses: object = None
  trajectory_sampling: object = None
"""
_LOADER = """
import pickle, sys, warnings
import numpy as np
warnings.simplefilter("error")
with open(sys.argv[1], "rb") as f:
  sub = pickle.load(f)
names = ("predictions", "first_stage_predictions", "second_stage_predictions")
keys = [k for k in names if k in sub]
n = 0
for key in keys:
  for d in sub[key]:
    for token, traj in d.items():
      assert type(traj).__module__ == "navsim.common.dataclasses", type(traj)
      assert traj.poses.shape == (8, 3) and traj.poses.dtype == np.float32
      assert traj.trajectory_sampling.num_poses == 8
      n += 1
np.save(sys.argv[2], np.stack([t.poses for t in sub[keys[-1]][0].values()]))
print("numpy", np.__version__, "loaded", n, "trajectories")
"""


def write_navsim_stubs(root):
  """Writes importable navsim.common.dataclasses and nuplan...trajectory_sampling stand-ins."""
  sampling = "nuplan.planning.simulation.trajectory.trajectory_sampling"
  for module, text in (
    ("navsim.common.dataclasses", _TRAJECTORY_STUB),
    (sampling, _SAMPLING_STUB),
  ):
    parts = module.split(".")
    for i in range(1, len(parts)):
      pkg = root.joinpath(*parts[:i])
      pkg.mkdir(parents=True, exist_ok=True)
      (pkg / "__init__.py").touch()
    root.joinpath(*parts[:-1], parts[-1] + ".py").write_text(text)
  return root


@pytest.mark.skipif(
  not os.environ.get("NUMPY1_PYTHON"), reason="set NUMPY1_PYTHON to a Python with numpy < 2"
)
def test_loads_under_numpy1(tmp_path):
  python = os.environ["NUMPY1_PYTHON"]
  version = subprocess.run(
    [python, "-c", "import numpy; print(numpy.__version__)"],
    capture_output=True,
    text=True,
    check=True,
  ).stdout.strip()
  assert version.startswith("1."), f"NUMPY1_PYTHON={python} has numpy {version}"
  stubs = write_navsim_stubs(tmp_path / "stubs")
  (tmp_path / "load.py").write_text(textwrap.dedent(_LOADER))
  _, v1, _, v2 = _write_both(tmp_path)
  env = {**os.environ, "PYTHONPATH": str(stubs)}
  for path, key in ((v1, "predictions"), (v2, "second_stage_predictions")):
    out = tmp_path / f"{path.parent.name}.npy"
    done = subprocess.run(
      [python, str(tmp_path / "load.py"), str(path), str(out)],
      capture_output=True,
      text=True,
      env=env,
      check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("numpy 1."), done.stdout
    expect = submission.read_submission_poses(path)
    np.testing.assert_array_equal(np.load(out), np.stack(list(expect[key][0].values())))


def _drop_navsim_modules():
  for name in list(sys.modules):
    if name.split(".")[0] in ("navsim", "nuplan"):
      del sys.modules[name]


def test_written_with_navsim_installed_too(tmp_path, monkeypatch):
  # NAVSIM's own classes importable (stand-ins on sys.path): the same portable pickle.
  monkeypatch.syspath_prepend(str(write_navsim_stubs(tmp_path / "stubs")))
  _drop_navsim_modules()
  try:
    path = tmp_path / "submission.pkl"
    submission.write_submission(path, team=TEAM, predictions={"0" * 16: _poses()})
    with submission._trajectory_classes() as (_, _, real):
      assert real
      sub = pickle.loads(path.read_bytes())
  finally:
    _drop_navsim_modules()
  modules = {m for m, _ in pickle_globals(path.read_bytes())}
  assert modules <= ALLOWED_MODULES, modules
  np.testing.assert_array_equal(sub["predictions"][0]["0" * 16].poses, _poses().astype(np.float32))


def test_submission_v1_and_v2_unpickle_as_navsim_classes(tmp_path):
  team = {k: "x" for k in submission.TEAM_FIELDS}
  poses = toy_scene.constant_velocity_poses(5.0)
  p1 = tmp_path / "v1.pkl"
  submission.write_submission(p1, team=team, predictions={"tok": poses})
  p2 = tmp_path / "v2.pkl"
  submission.write_submission(
    p2, team=team, first_stage_predictions={"a": poses}, second_stage_predictions={"b" * 17: poses}
  )
  got = submission.read_submission_poses(p2)
  np.testing.assert_allclose(got["second_stage_predictions"][0]["b" * 17], poses, rtol=1e-6)
  with open(p1, "rb") as f:
    raw = f.read()
  assert b"navsim.common.dataclasses" in raw and b"TrajectorySampling" in raw
  with submission._trajectory_classes():
    sub = pickle.loads(raw)
  traj = sub["predictions"][0]["tok"]
  assert type(traj).__module__ == "navsim.common.dataclasses"
  assert traj.trajectory_sampling.num_poses == 8 and traj.poses.dtype == np.float32
