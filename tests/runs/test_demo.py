"""The demo's report from (small) evaluation summaries and a training log."""

import json

import numpy as np

from drivefuture_jax.metrics.intervals import bootstrap_interval, paired_difference
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.runs.demo import (
  COLUMNS,
  SCORER_ARMS,
  demo_runs,
  scorer_table,
  training_sample_split,
  write_report,
)
from tests.conftest import tiny_config


def test_report_tables_intervals_spread_and_figures(tmp_path):
  workdirs = {}
  for perception in ("camera", "bev_raster"):
    workdirs[perception] = tmp_path / f"train_{perception}"
    workdirs[perception].mkdir()
    with open(workdirs[perception] / "metrics.jsonl", "w") as f:
      for step in (10, 20, 30):
        f.write(json.dumps({"step": step, "plan": 1.0 / step, "bev": 0.5}) + "\n")
      f.write(json.dumps({"step": 30, "split": "val", "plan": 0.1, "bev": 0.1}) + "\n")
  means = {key: 0.5 for key, _ in COLUMNS}
  rng = np.random.default_rng(1)
  planner_scores = rng.uniform(0.5, 0.9, 10)

  def summary(name, scores, **extra):
    folder = tmp_path / "eval" / name
    _one_stage(folder, {f"t{i}": v for i, v in enumerate(scores)})
    score = float(np.mean(scores))
    return {
      "means": {**means, "score": score},
      "valid": len(scores),
      "tokens": 10,
      "outputs": {"scores": str(folder / "scores.csv")},
      **extra,
    }

  summaries = {
    "DriveFuture (camera)": summary(
      "camera", planner_scores, proposal_spread_m=2.5, human_spread_m=8.0
    ),
    "constant velocity": summary("cv", np.full(9, 0.5)),
  }
  train = {"DriveFuture (camera)": summary("camera_train", planner_scores[:5] + 0.05)}
  report = write_report(
    tmp_path, summaries, workdirs, tiny_config(), seconds=90.0, train_summaries=train
  )
  text = report.read_text()
  interval = bootstrap_interval(planner_scores[None]).format()
  assert f"| DriveFuture (camera) | 10/10 | {interval} |" in text and "| 2.50 |" in text
  assert "| constant velocity | 9/10 | 50.0 [50.0, 50.0] |" in text
  assert "human endpoints spread 8.00 m" in text
  train_interval = bootstrap_interval(planner_scores[None, :5] + 0.05).format()
  assert "On training scenes (`synthetic_train_sample`" in text and f"| 5/10 | {train_interval} |" in text
  assert (tmp_path / "figures" / "training.png").stat().st_size > 0
  assert (tmp_path / "figures" / "guidance_schedule.png").stat().st_size > 0
  scores = json.loads((tmp_path / "scores.json").read_text())
  assert scores["DriveFuture (camera)"]["score"] == float(np.mean(planner_scores))


def test_demo_runs_train_both_perceptions_and_the_baselines(tmp_path):
  runs = demo_runs({"camera": tmp_path / "a", "bev_raster": tmp_path / "b"})
  assert list(runs) == [
    "DriveFuture (camera)",
    "DriveFuture (camera), PFG off",
    "DriveFuture (bev_raster)",
    "DriveFuture (bev_raster), PFG off",
    "constant velocity",
    "kinematic (constant acceleration)",
    "human",
  ]
  assert runs["DriveFuture (bev_raster), PFG off"]["workdir"] == tmp_path / "b"
  assert runs["human"] == {"baseline": "human"}


def test_training_sample_takes_as_many_training_logs_as_the_test_split_evenly(tmp_path):
  logs = tmp_path / "openscene" / "navsim_logs"
  names = {"synthetic_train": [f"log_{i:02d}" for i in range(24)], "synthetic_test": ["t0", "t1"]}
  for split, stems in names.items():
    (logs / split).mkdir(parents=True)
    for stem in stems:
      (logs / split / f"{stem}.pkl").write_bytes(b"")
  (tmp_path / "splits").mkdir()
  path = training_sample_split(tmp_path)
  split = resolve_split(path, NavsimPaths.of_world(tmp_path))
  assert split.name == "synthetic_train_sample" and split.data_split == "synthetic_train"
  assert split.scene_filter.log_names == ("log_00", "log_12")
  train = resolve_split("synthetic_train", NavsimPaths.of_world(tmp_path)).scene_filter
  assert (split.scene_filter.num_history_frames, split.scene_filter.frame_interval) == (
    train.num_history_frames,
    train.frame_interval,
  )
  for stem in names["synthetic_test"]:
    (logs / "synthetic_test" / f"{stem}.pkl").unlink()
  with pytest.raises(ValueError, match="generate the world again"):
    training_sample_split(tmp_path)


def _one_stage(folder, scores):
  folder.mkdir(parents=True)
  lines = ["token,valid,score"] + [f"{t},True,{v}" for t, v in scores.items()]
  (folder / "scores.csv").write_text("\n".join(lines) + "\n")
  (folder / "summary.json").write_text(json.dumps({"score": float(np.mean(list(scores.values())))}))


def _two_stage(folder, groups):
  folder.mkdir(parents=True)
  values = {g: {"score": v} for g, v in groups.items()}
  summary = {"score": float(np.mean(list(groups.values()))), "two_stage": {"group_values": values}}
  (folder / "summary.json").write_text(json.dumps(summary))


def test_scorer_table_intervals_and_differences_to_the_medoid(tmp_path):
  rng = np.random.default_rng(0)
  medoid = rng.uniform(0.3, 0.7, 40)
  better = np.clip(medoid + 0.2, 0, 1)
  folders = {"synthetic_test": {}, "synthetic_hard_two_stage": {}}
  for _, folder, _, _ in SCORER_ARMS:
    values = medoid if folder == "medoid" else better
    one = tmp_path / "one" / folder
    _one_stage(one, {f"t{i:02d}": v for i, v in enumerate(values)})
    two = tmp_path / "two" / folder
    _two_stage(two, {f"g{i:02d}": v for i, v in enumerate(values[:12])})
    folders["synthetic_test"][folder] = one
    folders["synthetic_hard_two_stage"][folder] = two
  lines = scorer_table(folders)
  rows = {line.split(" | ")[0].strip("| "): line for line in lines if line.startswith("| ")}
  assert set(rows) >= {name for name, _, _, _ in SCORER_ARMS}
  medoid_row = rows["DriveFuture, medoid"].split(" | ")
  assert medoid_row[1] == bootstrap_interval(medoid[None]).format() and medoid_row[2] == "-"
  alone = rows["scorer alone, over its vocabulary"].split(" | ")
  assert alone[2] == paired_difference(better[None], medoid[None]).format()
  assert alone[2].startswith("20.0 [")  # +0.2 on every token: the interval is a point
  assert alone[3] == bootstrap_interval(better[None, :12]).format()  # over the 12 groups
  workdir = tmp_path / "train"
  workdir.mkdir()
  (workdir / "metrics.jsonl").write_text(json.dumps({"step": 1, "plan": 1.0, "bev": 1.0}) + "\n")
  report = write_report(
    tmp_path, {}, {"camera": workdir}, tiny_config(), seconds=1.0, scorer=folders
  ).read_text()
  assert "## Learned scorer (GTRS-Dense)" in report and rows["DriveFuture, medoid"] in report
