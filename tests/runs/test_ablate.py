"""The ablation harness on the tiny world: shared trainings, resume, the table and its numbers."""

import csv
import json

import numpy as np
import pytest

from drivefuture_jax.metrics.intervals import bootstrap_interval, paired_difference
from drivefuture_jax.runs import ablate
from drivefuture_jax.runs.configs import load_config
from tests.conftest import TINY_CONFIG


def test_rows_and_presets_resolve_in_order():
  assert ablate.resolve_rows("demo") == ["full", "no_wm", "no_pfg"]
  assert ablate.resolve_rows("no_pfg,table4") == [
    "no_pfg",
    "no_future_frames",
    "mse",
    "no_heuristic",
    "full",
  ]
  with pytest.raises(ValueError, match="unknown ablation row 'nope'"):
    ablate.resolve_rows("full,nope")


def test_rows_that_change_only_the_sampler_share_the_training():
  key = ablate.training_key
  assert key(ablate.ROWS["full"]) == key(ablate.ROWS["no_pfg"]) == key(ablate.ROWS["no_tweedie"])
  assert key(ablate.ROWS["no_wm"]) != key(ablate.ROWS["full"])
  assert key(ablate.ROWS["mse"]) != key(ablate.ROWS["no_future_frames"])


def test_every_row_builds_a_valid_config():
  base = load_config(TINY_CONFIG)
  for name, row in ablate.ROWS.items():
    config = ablate._with(base, (*row.train, *row.sample), seed=3)
    assert config.seed == 3, name


@pytest.mark.slow
def test_sweep_trains_once_per_training_resumes_and_writes_the_table(
  tiny_world, tmp_path, monkeypatch
):
  for k, v in tiny_world.items():
    monkeypatch.setenv(k, v)
  config = load_config(TINY_CONFIG, ["train.epochs=1", "data.cache_workers=0"])
  sweep = ablate.Sweep(
    config=config,
    rows=("full", "no_pfg"),
    seeds=(0,),
    splits=("synthetic_test",),
    out=tmp_path,
  )
  table = ablate.run_sweep(sweep, progress=False)
  assert sorted(p.name for p in (tmp_path / "train").iterdir()) == ["base"]  # one training
  assert sorted(p.name for p in (tmp_path / "train" / "base").iterdir()) == ["seed0"]
  text = table.read_text()
  assert "| full |" in text and "| no_pfg |" in text
  with open(tmp_path / "table.csv") as f:
    rows = {r["row"]: r for r in csv.DictReader(f)}
  assert rows["full"]["diff"] == "" and rows["no_pfg"]["diff"] != ""
  # the table's numbers are the intervals of the per-token scores
  full = ablate.cell_values(sweep, "full", "synthetic_test", "score")
  off = ablate.cell_values(sweep, "no_pfg", "synthetic_test", "score")
  assert full.shape[0] == 1 and full.shape == off.shape
  assert float(rows["full"]["score"]) == pytest.approx(bootstrap_interval(full).mean)
  assert float(rows["no_pfg"]["diff_low"]) == pytest.approx(paired_difference(off, full).low)
  assert (tmp_path / "epdms.png").stat().st_size > 0
  # resume: a lost evaluation is redone, nothing is trained again
  (sweep.eval_dir("no_pfg", 0, "synthetic_test") / "summary.json").unlink()
  monkeypatch.setattr(ablate, "train", lambda *a, **k: pytest.fail("trained again"))
  ablate.run_sweep(sweep, progress=False)
  summary = json.loads((sweep.eval_dir("no_pfg", 0, "synthetic_test") / "summary.json").read_text())
  assert np.isfinite(summary["score"])
