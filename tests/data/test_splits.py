"""Hand-written flat split files: `data_split` next to NAVSIM's SceneFilter fields, one level.

Uses the hand-built logs of `conftest.py` (split "mini": log_a with 20 frames, frame 5 without
route; log_b with 6 frames).
"""

from __future__ import annotations

import pytest
import yaml

from drivefuture_jax.data import splits
from drivefuture_jax.data.errors import SplitError
from drivefuture_jax.data.scenes import SceneFilter

from .conftest import token_of

# Every field of NAVSIM's SceneFilter (navsim/common/dataclasses.py), as a user writes them.
FLAT = {
  "data_split": "mini",
  "num_history_frames": 4,
  "num_future_frames": 4,
  "frame_interval": 2,
  "has_route": True,
  "max_scenes": None,
  "log_names": ["log_a", "log_b"],
  "tokens": None,
  "include_synthetic_scenes": False,
  "all_mapping": None,
  "synthetic_scene_tokens": None,
  "reactive_synthetic_initial_tokens": None,
  "non_reactive_synthetic_initial_tokens": None,
}


def _write(path, data):
  path.write_text(yaml.safe_dump(data, sort_keys=False))
  return path


def test_flat_file_equals_the_nested_form(tmp_path, paths):
  flat = splits.resolve_split(_write(tmp_path / "flat.yaml", FLAT), paths)
  nested_fields = {k: v for k, v in FLAT.items() if k not in ("data_split", "all_mapping")}
  _write(tmp_path / "nested.yaml", {"data_split": "mini", "scene_filter": nested_fields})
  nested = splits.resolve_split("nested", paths, splits_dir=tmp_path)
  assert flat.name == "flat" and flat.data_split == "mini"
  assert flat.scene_filter == nested.scene_filter
  assert flat.scene_filter == SceneFilter(
    num_history_frames=4, num_future_frames=4, frame_interval=2, log_names=["log_a", "log_b"]
  )
  assert flat.two_stage_mapping is None and flat.two_stage_folder is None
  loader = flat.scene_loader(paths, sensors=False)
  assert loader.tokens == nested.scene_loader(paths, sensors=False).tokens
  assert loader.tokens[0] == token_of(1, 3)
  # By name from a splits folder, too.
  assert splits.resolve_split("flat", paths, splits_dir=tmp_path).scene_filter == flat.scene_filter


def test_flat_file_with_few_fields_tokens_and_navsim_header(tmp_path, paths):
  # NAVSIM's scene_filter YAML copied as is (hydra header included) plus a data_split line.
  data = {
    "_target_": "navsim.common.dataclasses.SceneFilter",
    "_convert_": "all",
    "data_split": "mini",
    "name": "picked",
    "num_future_frames": 4,
    "frame_interval": 1,
    "tokens": [token_of(1, 6), token_of(1, 10)],
  }
  split = splits.resolve_split(_write(tmp_path / "mine.yaml", data), paths)
  assert split.name == "picked" and split.scene_filter.num_history_frames == 4
  assert split.scene_filter.has_route is True and split.scene_filter.frame_interval == 1
  loader = split.scene_loader(paths, sensors=False)
  assert loader.tokens == [token_of(1, 6), token_of(1, 10)]
  capped = splits.resolve_split(_write(tmp_path / "cap.yaml", {**data, "max_scenes": 1}), paths)
  assert len(capped.scene_loader(paths, sensors=False).tokens) == 1


def test_flat_fields_override_a_scene_filter_file(tmp_path, paths):
  base = _write(tmp_path / "base_filter.yaml", {"num_future_frames": 4, "frame_interval": 4})
  data = {"data_split": "mini", "scene_filter_file": base.name, "frame_interval": 1}
  split = splits.resolve_split(_write(tmp_path / "over.yaml", data), paths)
  assert split.scene_filter.num_future_frames == 4 and split.scene_filter.frame_interval == 1
  assert split.sources == (tmp_path / "over.yaml", base)


def test_flat_two_stage_file_with_inline_mapping(tmp_path, paths):
  mapping = [[token_of(1, 4), token_of(1, 3), [["a" * 17, "b" * 17]]]]
  data = {
    "data_split": "mini",
    "two_stage_folder": "hard_two_stage",
    "num_future_frames": 8,
    "frame_interval": 1,
    "tokens": [token_of(1, 4), token_of(1, 3)],
    "include_synthetic_scenes": True,
    "reactive_synthetic_initial_tokens": ["a" * 17, "b" * 17],
    "reactive_all_mapping": mapping,
  }
  split = splits.resolve_split(_write(tmp_path / "two.yaml", data), paths)
  assert split.two_stage_folder == "hard_two_stage"
  assert split.two_stage_mapping.groups[0].synthetic_pairs == (("a" * 17, "b" * 17),)
  # The mapping is checked against the filter's token lists.
  bad = {**data, "tokens": [token_of(1, 4)]}
  with pytest.raises(SplitError, match="not in the filter's tokens"):
    splits.resolve_split(_write(tmp_path / "bad.yaml", bad), paths)


def test_flat_typo_is_refused_with_the_file_key_and_accepted_keys(tmp_path, paths):
  path = _write(tmp_path / "typo.yaml", {**FLAT, "num_futur_frames": 3})
  with pytest.raises(SplitError) as err:
    splits.resolve_split(path, paths)
  msg = str(err.value)
  assert str(path) in msg and "'num_futur_frames'" in msg
  assert "did you mean 'num_future_frames'?" in msg
  for accepted in ("data_split", "scene_filter_file", "num_future_frames", "log_names", "tokens"):
    assert accepted in msg.split("did you mean")[1], accepted


def test_flat_file_without_data_split(tmp_path, paths):
  # A typo of data_split: the file looks like a NAVSIM scene_filter file; the key is still named.
  fields = {k: v for k, v in FLAT.items() if k != "data_split"}
  path = _write(tmp_path / "nosplit.yaml", {**fields, "data_splt": "mini"})
  with pytest.raises(SplitError, match=r"unknown keys 'data_splt' \(did you mean 'data_split'\?\)"):
    splits.resolve_split(path, paths)
  path = _write(tmp_path / "nosplit.yaml", fields)
  with pytest.raises(
    SplitError, match=r"nosplit.yaml holds SceneFilter fields but no 'data_split'.*add"
  ):
    splits.resolve_split(path, paths)


def test_flat_and_nested_conflicts_and_bad_values(tmp_path, paths):
  both = {"data_split": "mini", "frame_interval": 1, "scene_filter": {"frame_interval": 2}}
  with pytest.raises(SplitError, match="frame_interval given both at the top level and under"):
    splits.resolve_split(_write(tmp_path / "both.yaml", both), paths)
  single = {**FLAT, "tokens": token_of(1, 3)}
  with pytest.raises(SplitError, match=r"single.yaml: invalid scene filter .*tokens"):
    splits.resolve_split(_write(tmp_path / "single.yaml", single), paths)
  neg = {**FLAT, "num_history_frames": 0}
  with pytest.raises(SplitError, match=r"neg.yaml: invalid scene filter .*num_history_frames"):
    splits.resolve_split(_write(tmp_path / "neg.yaml", neg), paths)
  nested_typo = {"data_split": "mini", "scene_filter": {"has_rout": False}}
  with pytest.raises(SplitError, match=r"'has_rout' \(did you mean 'has_route'\?\)"):
    splits.resolve_split(_write(tmp_path / "nested_typo.yaml", nested_typo), paths)
