"""MetricLogger records: one JSON line per write, told apart by split, read back by split."""

import json

from drivefuture_jax.training.logging import MetricLogger, read_metrics


def test_train_and_validation_records_are_read_back_by_split(tmp_path):
  logger = MetricLogger(tmp_path, tensorboard=False)
  logger.write(1, {"loss": 2.0})
  logger.write(2, {"loss": 1.5, "plan": 0.1})
  logger.write(2, {"loss": 1.7}, split="val")
  logger.close()
  train, val = read_metrics(tmp_path), read_metrics(tmp_path, split="val")
  assert [(r["step"], r["loss"]) for r in train] == [(1, 2.0), (2, 1.5)]
  assert [(r["step"], r["loss"]) for r in val] == [(2, 1.7)]
  lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
  assert [json.loads(line)["split"] for line in lines] == ["train", "train", "val"]


def test_records_without_a_split_are_training_records(tmp_path):
  (tmp_path / "metrics.jsonl").write_text('{"step": 3, "loss": 1.0}\n\n')
  assert read_metrics(tmp_path) == [{"step": 3, "loss": 1.0}]
  assert read_metrics(tmp_path, split="val") == []
  assert read_metrics(tmp_path / "missing") == []


def test_a_disabled_logger_writes_nothing(tmp_path):
  logger = MetricLogger(tmp_path / "run", enabled=False)
  logger.write(1, {"loss": 1.0})
  logger.close()
  assert not (tmp_path / "run").exists()
