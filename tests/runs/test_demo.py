"""The demo's report from (small) evaluation summaries and a training log."""

import json

import numpy as np

from drivefuture_jax.metrics.intervals import bootstrap_interval, paired_difference
from drivefuture_jax.runs.demo import COLUMNS, SCORER_ARMS, scorer_table, write_report
from tests.conftest import tiny_config


def test_report_table_and_figures(tmp_path):
  workdir = tmp_path / "train"
  workdir.mkdir()
  with open(workdir / "metrics.jsonl", "w") as f:
    for step in (10, 20, 30):
      f.write(json.dumps({"step": step, "plan": 1.0 / step, "bev": 0.5}) + "\n")
  means = {key: 0.5 for key, _ in COLUMNS}
  summaries = {
    "DriveFuture (PFG)": {"means": {**means, "score": 0.71}, "valid": 10, "tokens": 10},
    "constant velocity": {"means": means, "valid": 9, "tokens": 10},
  }
  report = write_report(tmp_path, summaries, workdir, tiny_config(), seconds=90.0)
  text = report.read_text()
  assert "| DriveFuture (PFG) | 10/10 |" in text and "| 71.0 |" in text
  assert "| constant velocity | 9/10 |" in text
  assert (tmp_path / "figures" / "training.png").stat().st_size > 0
  assert (tmp_path / "figures" / "guidance_schedule.png").stat().st_size > 0
  assert json.loads((tmp_path / "scores.json").read_text())["DriveFuture (PFG)"]["score"] == 0.71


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
    tmp_path, {}, workdir, tiny_config(), seconds=1.0, scorer=folders
  ).read_text()
  assert "## Learned scorer (GTRS-Dense)" in report and rows["DriveFuture, medoid"] in report
