"""config.json records and the refusal to resume or evaluate a run of another model."""

import json

import pytest

from drivefuture_jax.training.checkpointing import (
  CheckpointError,
  check_config_matches,
  save_config_json,
)


def test_record_round_trip_and_mismatch_names_the_field(tmp_path):
  record = {"model": {"d_model": 32, "image_size": [32, 128]}, "diffusion": {"steps": 10}}
  save_config_json(tmp_path, record)
  assert json.loads((tmp_path / "config.json").read_text()) == record
  check_config_matches(tmp_path, record)
  # sections other than model and diffusion may change (a longer schedule, other sampler)
  check_config_matches(tmp_path, {**record, "train": {"epochs": 9}})
  other = {**record, "model": {"d_model": 64, "image_size": [32, 128]}}
  with pytest.raises(CheckpointError, match="model.d_model: saved 32 vs now 64"):
    check_config_matches(tmp_path, other)


def test_a_folder_without_config_json_accepts_anything(tmp_path):
  check_config_matches(tmp_path, {"model": {"d_model": 1}})
