"""Config loading: variants, locking, overrides, shipped configs and a run's config.json."""

import json

import pytest

from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import (
  CONFIGS_DIR,
  config_file,
  load_config,
  load_run_config,
  split_overrides,
  split_path_and_variant,
)
from drivefuture_jax.training.checkpointing import CheckpointError, save_config_json
from tests.conftest import ROOT


def test_variant_is_the_text_after_the_colon():
  path, variant = split_path_and_variant("configs/demo.py:tiny")
  assert str(path) == "configs/demo.py" and variant == "tiny"
  path, variant = split_path_and_variant("/a/b.py")
  assert str(path) == "/a/b.py" and variant is None


def test_tiny_variant_changes_only_sizes_and_keeps_the_structure():
  demo = load_config(ROOT / "configs" / "demo.py")
  tiny = load_config(f"{ROOT / 'configs' / 'demo.py'}:tiny")
  assert tiny.model.d_model == 32 and demo.model.d_model == 64
  assert tiny.sampler.num_proposals == 6 and tiny.train.batch_size == 2
  assert set(tiny.keys()) == set(demo.keys())
  for section in demo.keys():
    if hasattr(demo[section], "keys"):
      assert set(tiny[section].keys()) == set(demo[section].keys()), section
  with pytest.raises(ValueError, match="variants"):
    load_config(f"{ROOT / 'configs' / 'demo.py'}:huge")
  with pytest.raises(ValueError, match="no variants"):
    load_config(f"{ROOT / 'configs' / 'navtrain.py'}:tiny")


def test_configs_are_locked_and_overrides_keep_types():
  config = load_config(
    ROOT / "configs" / "demo.py", ["train.learning_rate=1", "model.use_wm=false"]
  )
  assert config.train.learning_rate == 1.0 and isinstance(config.train.learning_rate, float)
  assert config.model.use_wm is False
  with pytest.raises(AttributeError):
    config.train.no_such_field = 3  # locked: a typo cannot add a field
  with pytest.raises(KeyError, match="no field 'train.no_such_field'"):
    load_config(ROOT / "configs" / "demo.py", ["train.no_such_field=3"])
  with pytest.raises(ValueError, match="a.b=value"):
    load_config(ROOT / "configs" / "demo.py", ["train.epochs"])


def test_shipped_configs_are_found_by_name_from_anywhere(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  assert config_file("configs/demo.py") == CONFIGS_DIR / "demo.py"
  assert config_file("navtrain.py") == CONFIGS_DIR / "navtrain.py"
  assert load_config("configs/demo.py:tiny").model.d_model == 32
  with pytest.raises(FileNotFoundError, match="configs/demo.py"):
    config_file("configs/nope.py")


def test_split_overrides():
  overrides, rest = split_overrides(["--config.a.b=1", "--split", "x", "--config.c=d"])
  assert overrides == ["a.b=1", "c=d"] and rest == ["--split", "x"]


def test_run_config_round_trip(tmp_path):
  config = load_config(f"{ROOT / 'configs' / 'demo.py'}:tiny")
  save_config_json(tmp_path, build.record(config))
  loaded = load_run_config(tmp_path)
  assert build.record(loaded) == build.record(config)
  assert json.loads((tmp_path / "config.json").read_text())["model"]["d_model"] == 32
  with pytest.raises(CheckpointError, match="not a training workdir"):
    load_run_config(tmp_path / "missing")
