"""The ablation harness on the tiny world: shared trainings, resume, the table and its numbers."""

import csv
import json

import numpy as np
import pytest

from drivefuture_jax.data.synthetic import scenarios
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


def test_table_scores_each_scenario_family_on_its_tokens(tmp_path):
  scores = {  # hand-made per-token scores of two rows, one seed
    "full": {"t0": 0.9, "t1": 0.7, "t2": 0.2, "t3": 0.4, "t4": 1.0, "t5": 0.5},
    "no_wm": {"t0": 0.5, "t1": 0.3, "t2": 0.6, "t3": 0.6, "t4": 1.0, "t5": 0.1},
  }
  for row, per_token in scores.items():
    folder = tmp_path / "eval" / row / "seed0" / "synthetic_test"
    folder.mkdir(parents=True)
    lines = ["token,valid,score"] + [f"{t},True,{v}" for t, v in per_token.items()]
    (folder / "scores.csv").write_text("\n".join(lines) + "\n")
    (folder / "summary.json").write_text(json.dumps({"score": np.mean(list(per_token.values()))}))
  labels = {"t0": "lead_brake", "t1": "lead_brake", "t2": "cut_in", "t3": "cut_in", "t4": "default"}
  scenarios.write_labels(tmp_path / "data", ("lead_brake", "cut_in", "default"), {}, labels)
  sweep = ablate.Sweep(
    config=load_config(TINY_CONFIG),
    rows=("full", "no_wm"),
    seeds=(0,),
    splits=("synthetic_test",),
    out=tmp_path,
    labels_root=tmp_path / "data",
  )
  ablate.write_table(sweep)
  with open(tmp_path / "table.csv") as f:
    rows = {r["row"]: r for r in csv.DictReader(f)}
  expect = {"full": (0.8, 0.3, 1.0), "no_wm": (0.4, 0.6, 1.0)}
  for row, (lead, cut, default) in expect.items():
    r = rows[row]
    assert float(r["scenario_lead_brake"]) == pytest.approx(lead)
    assert float(r["scenario_cut_in"]) == pytest.approx(cut)
    assert float(r["scenario_default"]) == pytest.approx(default)
    assert (r["scenario_lead_brake_tokens"], r["scenario_cut_in_tokens"]) == ("2", "2")
    assert float(r["score"]) == pytest.approx(np.mean(list(scores[row].values())))  # t5 too
  text = (tmp_path / "table.md").read_text()
  assert "### synthetic_test by scenario family" in text
  assert "| lead_brake (2 tokens) | cut_in (2 tokens) | default (1 tokens) |" in text
  assert "| no_wm | 40.0 [" in text and "| 60.0 [" in text
  # a world without labels: no family columns
  (tmp_path / "data" / scenarios.LABELS_FILE).unlink()
  ablate.write_table(sweep)
  assert "scenario_" not in (tmp_path / "table.csv").read_text()


def test_two_stage_intervals_resample_seeds_and_groups(tmp_path):
  """A two-stage cell: NAVSIM's aggregate is the groups' mean; the interval resamples groups."""
  rng = np.random.default_rng(0)
  split = "synthetic_hard_two_stage"
  values = {row: rng.uniform(0, 1, (2, 5)) for row in ("full", "no_pfg")}  # 2 seeds x 5 groups
  for row, v in values.items():
    for seed in range(2):
      folder = tmp_path / "eval" / row / f"seed{seed}" / split
      folder.mkdir(parents=True)
      groups = {f"g{i}": {"score": float(v[seed, i])} for i in range(5)}
      summary = {"score": float(v[seed].mean()), "two_stage": {"group_values": groups}}
      (folder / "summary.json").write_text(json.dumps(summary))
  sweep = ablate.Sweep(
    config=load_config(TINY_CONFIG),
    rows=("full", "no_pfg"),
    seeds=(0, 1),
    splits=(split,),
    out=tmp_path,
    labels_root=tmp_path / "no_labels",
  )
  ablate.write_table(sweep)
  with open(tmp_path / "table.csv") as f:
    rows = {r["row"]: r for r in csv.DictReader(f)}
  assert rows["full"]["units"] == "5"
  full = bootstrap_interval(values["full"])
  assert float(rows["full"]["score"]) == pytest.approx(values["full"].mean())
  assert (float(rows["full"]["score_low"]), float(rows["full"]["score_high"])) == pytest.approx(
    (full.low, full.high)
  )
  assert full.low < full.mean < full.high
  diff = paired_difference(values["no_pfg"], values["full"])
  assert float(rows["no_pfg"]["diff_high"]) == pytest.approx(diff.high)
