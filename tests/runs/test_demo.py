"""The demo's report from (small) evaluation summaries and a training log."""

import json

from drivefuture_jax.runs.demo import COLUMNS, write_report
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
