"""Data roots from the environment: the layout below them and errors naming the variable."""

from __future__ import annotations

import pytest

from drivefuture_jax.data.errors import DataRootError
from drivefuture_jax.data.paths import NavsimPaths


def test_paths_name_the_variable_when_unset_or_absent(tmp_path):
  empty = NavsimPaths.from_env({})
  with pytest.raises(DataRootError, match="OPENSCENE_DATA_ROOT is not set"):
    empty.navsim_logs("test")
  with pytest.raises(DataRootError, match="NUPLAN_MAPS_ROOT is not set"):
    empty.require_maps()
  with pytest.raises(DataRootError, match="NAVSIM_DEVKIT_ROOT"):
    NavsimPaths(navsim_devkit_root=tmp_path).require_devkit()
  absent = NavsimPaths.from_env({"OPENSCENE_DATA_ROOT": str(tmp_path / "nope")})
  with pytest.raises(DataRootError, match="is not a folder"):
    absent.require_openscene()


def test_paths_layout(paths, openscene_root):
  assert paths.navsim_logs("mini") == openscene_root / "navsim_logs" / "mini"
  assert paths.sensor_blobs("mini") == openscene_root / "sensor_blobs" / "mini"
  with pytest.raises(DataRootError, match="navsim_logs/trainval"):
    paths.navsim_logs("trainval")
  assert paths.metric_cache().parent.is_dir()
  assert paths.synthetic_sensor_blobs("navhard_two_stage") == (
    openscene_root / "navhard_two_stage" / "sensor_blobs"
  )


def test_a_world_layout_and_its_environment_round_trip(tmp_path):
  paths = NavsimPaths.of_world(tmp_path)
  assert paths.openscene_data_root == tmp_path / "openscene"
  assert paths.nuplan_maps_root == tmp_path / "maps"
  assert paths.navsim_exp_root == tmp_path / "exp"
  assert NavsimPaths.of_world(tmp_path, tmp_path / "elsewhere").navsim_exp_root == (
    tmp_path / "elsewhere"
  )
  env = paths.environment()
  assert env == {
    "OPENSCENE_DATA_ROOT": str(tmp_path / "openscene"),
    "NUPLAN_MAPS_ROOT": str(tmp_path / "maps"),
    "NAVSIM_EXP_ROOT": str(tmp_path / "exp"),
  }
  assert NavsimPaths.from_env(env) == paths
