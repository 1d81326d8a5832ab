"""NAVSIM's file formats as written: pickles numpy 1 loads, YAML NAVSIM's config loader reads."""

from __future__ import annotations

import pickle
import pickletools

import numpy as np
import yaml

from drivefuture_jax.data import pickles
from drivefuture_jax.data.synthetic import writers


def test_pickles_name_numpy_core_so_numpy_1_loads_them(world_root):
  # NAVSIM pins numpy 1.23/1.24, which has no `numpy._core` (numpy 2's name for it).
  files = sorted((world_root / "openscene").rglob("*.pkl"))
  assert len(files) > 5
  for path in files[:: max(1, len(files) // 8)]:
    data = path.read_bytes()
    names = [arg for op, arg, _ in pickletools.genops(data) if "GLOBAL" in op.name]
    assert names and not [n for n in names if n.startswith("numpy._core")], path
  obj = {"a": np.arange(3.0), "s": np.float32(2.5), "u": np.array(["car"], dtype="<U16")}
  back = pickle.loads(pickles.numpy1_pickle(obj))
  np.testing.assert_array_equal(back["a"], obj["a"])
  assert back["s"] == np.float32(2.5) and back["u"].dtype == obj["u"].dtype


def test_yaml_text_is_read_back_by_a_yaml_parser():
  mapping = {
    "name": "it's",
    "count": 3,
    "ratio": 0.25,
    "flag": False,
    "nothing": None,
    "empty": [],
    "tokens": ["a", "b"],
    "groups": [["0" * 16, "1" * 16, [["2" * 17, "3" * 17], ["4" * 17, "5" * 17]]]],
  }
  text = writers.yaml_text(mapping)
  assert yaml.safe_load(text) == mapping
  assert text.splitlines()[:2] == ["name: 'it''s'", "count: 3"]


def test_write_split_lays_out_navsims_two_files(tmp_path):
  mapping = [["0" * 16, "1" * 16, [["2" * 17, "3" * 17]]]]
  writers.write_split(
    tmp_path,
    "hard",
    "synthetic_hard",
    num_future_frames=8,
    log_names=["b", "a"],
    tokens=["1" * 16, "0" * 16],
    synthetic_tokens=["3" * 17, "2" * 17],
    mapping=mapping,
  )
  split = yaml.safe_load((tmp_path / "hard.yaml").read_text())
  assert split == {
    "defaults": [{"scene_filter": "hard"}],
    "data_split": "synthetic_hard",
    "reactive_all_mapping": mapping,
  }
  sf = yaml.safe_load((tmp_path / "scene_filter" / "hard.yaml").read_text())
  assert sf["_target_"] == "navsim.common.dataclasses.SceneFilter"
  assert (sf["num_history_frames"], sf["num_future_frames"], sf["frame_interval"]) == (4, 8, 1)
  assert sf["log_names"] == ["a", "b"] and sf["tokens"] == ["0" * 16, "1" * 16]
  assert sf["include_synthetic_scenes"] and sf["reactive_synthetic_initial_tokens"][0] == "2" * 17
  assert writers.lidar_path("log", "tok") == "log/MergedPointCloud/tok.pcd"
