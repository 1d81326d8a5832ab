"""Finding a run's checkpoint and the warm-start report file (restoring and warm-starting
trained runs: test_explore.py, test_training.py)."""

import json

import pytest

from drivefuture_jax.runs import restore
from drivefuture_jax.training.checkpointing import CheckpointError
from drivefuture_jax.training.warm_start import WarmStartReport


def test_resolve_checkpoint_from_a_workdir_or_a_step_folder(tmp_path):
  step = tmp_path / "run" / "checkpoints" / "12"
  step.mkdir(parents=True)
  assert restore.resolve_checkpoint(workdir=tmp_path / "run") == (tmp_path / "run", None)
  assert restore.resolve_checkpoint(checkpoint=step) == (tmp_path / "run", 12)
  with pytest.raises(CheckpointError, match="not a checkpoint folder"):
    restore.resolve_checkpoint(checkpoint=tmp_path / "run")
  with pytest.raises(CheckpointError, match="give --workdir"):
    restore.resolve_checkpoint()
  with pytest.raises(CheckpointError, match="does not exist; train first"):
    restore.resolve_checkpoint(workdir=tmp_path / "absent")


def test_has_checkpoint_needs_a_numbered_step(tmp_path):
  assert not restore.has_checkpoint(tmp_path)
  (tmp_path / "checkpoints" / "tmp").mkdir(parents=True)
  assert not restore.has_checkpoint(tmp_path)
  (tmp_path / "checkpoints" / "3").mkdir()
  assert restore.has_checkpoint(tmp_path)


def test_warm_start_report_file_lists_every_array(tmp_path):
  report = WarmStartReport(
    copied={"encoder.w": (3, 4)}, new={"world_model.b": (4,)}, unused={}, source="run step 2"
  )
  path = restore.write_warm_start_report(tmp_path, report)
  assert path == tmp_path / "warm_start.json"
  assert json.loads(path.read_text()) == {
    "source": "run step 2",
    "copied": {"encoder.w": [3, 4]},
    "new": {"world_model.b": [4]},
    "unused": {},
  }
  assert path.read_text().endswith("\n")
