"""train.py as a user runs it: a real process killed mid-epoch with SIGTERM, resumed, and
bit-identical to an uninterrupted run; then evaluate.py on the result writes every output.

The killed run is a train.py process; the uninterrupted run and the resumption train in this
process (`runs.training.train`, what train.py calls), and evaluate.py's argument and refusal
checks call its `main` here as well: one process of each command line stays, the rest reuse
this process's compiled programs.
"""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.stats import NAVTRAIN_STATS, trajectory_stats
from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.runs.training import train
from tests.conftest import ROOT, TINY_CONFIG, tiny_config

sys.path.insert(0, str(ROOT))
import evaluate  # noqa: E402

pytestmark = pytest.mark.slow


def _env(world):
  return {
    **os.environ,
    **world,
    "DRIVEFUTURE_JAX_CACHE": str(ROOT / ".jax_cache"),
    "JAX_PLATFORMS": "cpu",
  }


def _train_cmd(workdir, epochs=3):
  return [
    sys.executable,
    str(ROOT / "train.py"),
    "--config",
    TINY_CONFIG,
    "--workdir",
    str(workdir),
    f"--config.train.epochs={epochs}",
  ]


def _steps(workdir):
  path = workdir / "metrics.jsonl"
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _evaluate(runs, *args, timeout=600):
  """evaluate.py with `args`, in the runs' environment: the completed process."""
  cmd = [sys.executable, str(ROOT / "evaluate.py"), "--no-progress", *args]
  return subprocess.run(
    cmd, env=runs["env"], cwd=ROOT, capture_output=True, text=True, timeout=timeout
  )


@pytest.fixture(scope="module")
def runs(tiny_world, tmp_path_factory):
  base = tmp_path_factory.mktemp("runs")
  env = _env(tiny_world)
  full, killed = base / "full", base / "killed"
  with pytest.MonkeyPatch.context() as mp:
    for key, value in tiny_world.items():
      mp.setenv(key, value)
    train(tiny_config(["train.epochs=3"]), full, progress=False)
    proc = subprocess.Popen(
      _train_cmd(killed), env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    deadline = time.time() + 300
    while time.time() < deadline and len(_steps(killed)) < 3 and proc.poll() is None:
      time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out = proc.communicate(timeout=300)[0].decode()
    stopped_at = len(_steps(killed))
    # Resumed as train.py resumes an existing workdir (the function it calls).
    train(tiny_config(["train.epochs=3"]), killed, progress=False)
  return {"full": full, "killed": killed, "stopped_at": stopped_at, "kill_output": out, "env": env}


@pytest.fixture
def evaluate_main(runs, monkeypatch, capsys):
  """`evaluate_main(*args) -> (exit status, stderr)`: evaluate.py's `main` in this process."""
  for key in ("OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NAVSIM_EXP_ROOT"):
    monkeypatch.setenv(key, runs["env"][key])

  def run(*args):
    capsys.readouterr()
    try:
      code = evaluate.main(["--no-progress", "--workers", "1", *map(str, args)])
    except SystemExit as e:  # argparse's refusals
      code = e.code
    return code, capsys.readouterr().err

  return run


def test_sigterm_saves_and_resume_is_bit_identical(runs):
  from drivefuture_jax.runs.restore import load_trained_model

  assert "stopped by signal" in runs["kill_output"], runs["kill_output"][-2000:]
  full_steps = _steps(runs["full"])
  steps_per_epoch = len(full_steps) // 3
  assert 0 < runs["stopped_at"] < len(full_steps)
  assert runs["stopped_at"] % steps_per_epoch != 0, "the kill should land mid-epoch"
  assert [r["loss"] for r in _steps(runs["killed"])] == [r["loss"] for r in full_steps]
  a = load_trained_model(runs["full"])
  b = load_trained_model(runs["killed"])
  assert a.step == b.step == len(full_steps)
  for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_run_normalises_with_its_training_splits_own_statistics(runs):
  # No data.traj_stats given: train.py computes them from synthetic_train's feature cache, and
  # the run's config.json (what evaluation builds the model from) holds them, not navtrain's.
  saved = json.loads((runs["full"] / "config.json").read_text())["model"]
  want = trajectory_stats("synthetic_train", paths=NavsimPaths.from_env(runs["env"]))
  np.testing.assert_allclose(saved["traj_mean"], want.mean, rtol=1e-6)
  np.testing.assert_allclose(saved["traj_std"], want.std, rtol=1e-6)
  assert tuple(saved["traj_mean"]) != NAVTRAIN_STATS.mean


def test_evaluate_writes_every_output(runs):
  out = runs["full"] / "eval_smoke"
  args = ["--split", "synthetic_test", "--workdir", str(runs["full"]), "--output", str(out)]
  res = _evaluate(runs, *args, "--num-plots", "2", "--workers", "1")
  assert res.returncode == 0, res.stderr[-3000:]
  summary = json.loads((out / "summary.json").read_text())
  assert summary["tokens"] > 0 and summary["valid"] == summary["tokens"]
  assert 0.0 <= summary["score"] <= 1.0
  header = (out / "scores.csv").read_text().splitlines()[0].split(",")
  assert header[0] == "token" and "ego_progress" in header and header[-1] == "score"
  proposals = np.load(out / "proposals.npz")
  num_proposals = load_config(TINY_CONFIG).sampler.num_proposals
  assert proposals["proposals"].shape[1:] == (num_proposals, 8, 3)
  assert len(proposals["tokens"]) == summary["tokens"]
  assert (out / "submission.pkl").stat().st_size > 0
  assert len(list((out / "plots").glob("*.png"))) == 2


def test_evaluate_a_trained_run_on_a_split_given_as_a_yaml_path(runs, evaluate_main, tmp_path):
  # The feature cache names builds by the split's resolved name (the file's stem): a split given
  # as a path must find the build it has just made.
  split = tmp_path / "hand_written.yaml"
  split.write_text("data_split: synthetic_test\nnum_history_frames: 4\nnum_future_frames: 8\n")
  out = tmp_path / "out"
  code, err = evaluate_main("--split", split, "--workdir", runs["full"], "--output", out)
  assert code == 0, err[-3000:]
  summary = json.loads((out / "summary.json").read_text())
  assert summary["tokens"] > 0 and summary["valid"] == summary["tokens"]


@pytest.mark.parametrize("source", ["model", "baseline"])
def test_evaluate_passes_the_traffic_choice_on(runs, evaluate_main, tmp_path, source):
  # synthetic_test is one-stage (log replay by default): --traffic must reach the scorer.
  out = tmp_path / "out"
  args = ["--split", "synthetic_test", "--output", out, "--traffic", "reactive_idm"]
  if source == "model":
    args += ["--workdir", runs["full"]]
  else:
    args += ["--baseline", "constant_velocity", "--config", TINY_CONFIG]
  code, err = evaluate_main(*args, "--num-plots", "0")
  assert code == 0, err[-3000:]
  assert json.loads((out / "summary.json").read_text())["traffic"] == "reactive_idm"


@pytest.mark.parametrize(
  "args, message",
  [
    (["--workdir", "/nonexistent/run"], "does not exist"),
    (["--checkpoint", "/nonexistent/run/checkpoints/7"], "not a checkpoint folder"),
    (["--split", "no_such_split"], "no_such_split"),
  ],
)
def test_clear_errors(runs, evaluate_main, args, message, tmp_path):
  base = ["--split", "synthetic_test", "--workdir", str(runs["full"])]
  if args[0] == "--split":
    base = base[2:]
  elif args[0] in ("--workdir", "--checkpoint"):
    base = base[:2]
  code, err = evaluate_main(*base, *args, "--output", tmp_path / "out")
  assert code == 2, err[-2000:]
  assert message in err


def test_config_that_does_not_match_the_checkpoint(runs, evaluate_main, tmp_path):
  config = ROOT / "configs" / "demo.py"  # the demo's widths, not the tiny run's
  args = ["--split", "synthetic_test", "--workdir", runs["full"], "--config", config]
  code, err = evaluate_main(*args, "--output", tmp_path / "out")
  assert code == 2
  assert "differs from the one" in err and "model.d_model" in err


def test_resume_into_a_folder_of_other_settings_is_refused(runs, evaluate_main):
  out = runs["full"] / "eval_settings"
  args = ["--split", "synthetic_test", "--workdir", runs["full"], "--output", out]
  code, err = evaluate_main(*args, "--num-plots", "0")
  assert code == 0, err[-2000:]
  code, err = evaluate_main(*args, "--num-plots", "0", "--config.sampler.use_dspcfg=False")
  assert code == 2
  assert "holds results of another evaluation (differs in sampler)" in err
