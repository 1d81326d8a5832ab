"""The feature cache of a config: its command line; open_feature_cache builds what is missing."""

from __future__ import annotations

import pytest

from drivefuture_jax.runs.cache import main, open_feature_cache
from drivefuture_jax.runs.configs import load_config
from tests.data.conftest_features import make_world, world_paths

SPLIT = "synthetic_train"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  return make_world(tmp_path_factory)


def test_command_line(world, tmp_path, monkeypatch, capsys):
  monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(world / "openscene"))
  monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(world / "maps"))
  monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path / "exp"))
  args = ["--split", SPLIT, "--config", "configs/demo.py", "--no-progress", "--workers", "0"]
  sizes = ["--config.model.image_size=(16, 64)", "--config.model.bev_size=(16, 32)"]
  assert main([*args, "--cache-dir", str(tmp_path / "c"), *sizes]) == 0
  out = capsys.readouterr().out
  assert "7 built" in out and "tokens/s" in out and "KiB/token" in out
  assert main([*args, "--cache-dir", str(tmp_path / "c")]) == 1
  assert "other feature settings" in capsys.readouterr().err
  # Without --cache-dir the folder is named after the settings hash under NAVSIM_EXP_ROOT.
  assert main([*args, *sizes]) == 0
  assert len(list((tmp_path / "exp" / "training_cache").glob("drivefuture_*/manifest.json"))) == 1


def test_open_feature_cache_builds_a_missing_split_once(world, tmp_path, capsys):
  config = load_config(
    "configs/demo.py",
    [
      "model.image_size=(16, 64)",
      "model.bev_size=(16, 32)",
      "data.cache_workers=0",
      f"data.cache_dir='{tmp_path / 'c'}'",
    ],
  )
  paths = world_paths(world)
  cache = open_feature_cache(config, SPLIT, paths=paths, progress=False)
  assert len(cache) == 7 and "building it now" in capsys.readouterr().out
  again = open_feature_cache(config, SPLIT, paths=paths, progress=False)
  assert len(again) == 7 and "building" not in capsys.readouterr().out


def test_cache_workers_are_capped_by_the_usable_cpus(monkeypatch):
  from drivefuture_jax.runs import cache as runs_cache

  monkeypatch.setattr(runs_cache, "default_workers", lambda: 2)
  assert runs_cache.cache_workers(load_config("configs/navtrain.py")) == 2  # 8 asked for
  assert runs_cache.cache_workers(load_config("configs/demo.py:tiny")) == 0  # in-process
  monkeypatch.setattr(runs_cache, "default_workers", lambda: 16)
  assert runs_cache.cache_workers(load_config("configs/navtrain.py")) == 8
