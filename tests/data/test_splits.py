"""Split files: ours (flat, `data_split` next to NAVSIM's SceneFilter fields, or nested), NAVSIM's
own in a devkit checkout, the two-stage mapping, and the errors.

Uses the hand-built logs of `conftest.py` (split "mini": log_a with 20 frames, frame 5 without
route; log_b with 6 frames).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from drivefuture_jax.data import splits
from drivefuture_jax.data.errors import DataRootError, SplitError
from drivefuture_jax.data.paths import NavsimPaths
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


def test_two_stage_mapping_integrity():
  raw = [[token_of(1, 3), token_of(1, 2), [["a" * 17, "b" * 17], ["c" * 17, "d" * 17]]]]
  mapping = splits.TwoStageMapping.from_raw(raw, "m")
  assert mapping.stage_one_tokens() == (token_of(1, 3), token_of(1, 2))
  assert mapping.stage_two_tokens() == tuple(t * 17 for t in "abcd")
  mapping.validate(SceneFilter(tokens=[token_of(1, 3), token_of(1, 2)]))
  with pytest.raises(SplitError, match="not in the filter's tokens"):
    mapping.validate(SceneFilter(tokens=[token_of(1, 3)]))
  with pytest.raises(SplitError, match="not in the filter's lists"):
    mapping.validate(SceneFilter(reactive_synthetic_initial_tokens=["a" * 17]))
  with pytest.raises(SplitError, match="appears twice"):
    splits.TwoStageMapping.from_raw(raw + raw, "m").validate()
  with pytest.raises(SplitError, match="not 17 chars"):
    splits.TwoStageMapping.from_raw([["x" * 16, "y" * 16, [["short", "b" * 17]]]], "m").validate()
  with pytest.raises(SplitError, match="entry 0"):
    splits.TwoStageMapping.from_raw([["x", "y"]], "m")


def _fake_devkit(root: Path, name: str, data_split: str, sf: dict, mapping=None) -> Path:
  config = root / "navsim" / "planning" / "script" / "config" / "common" / "train_test_split"
  (config / "scene_filter").mkdir(parents=True, exist_ok=True)
  header = {"_target_": "navsim.common.dataclasses.SceneFilter", "_convert_": "all"}
  (config / "scene_filter" / f"{name}.yaml").write_text(yaml.safe_dump({**header, **sf}))
  tts = {"defaults": [{"scene_filter": name}], "data_split": data_split}
  if mapping is not None:
    tts["reactive_all_mapping"] = mapping
  (config / f"{name}.yaml").write_text(yaml.safe_dump(tts))
  return config


def test_our_split_file_with_inline_filter(tmp_path, paths):
  (tmp_path / "mine.yaml").write_text(
    "name: mine\ndata_split: mini\nscene_filter:\n  num_future_frames: 4\n  frame_interval: 2\n"
  )
  split = splits.resolve_split("mine", paths, splits_dir=tmp_path)
  assert split.data_split == "mini" and split.scene_filter.num_frames == 8
  assert split.scene_filter.frame_interval == 2 and split.two_stage_mapping is None
  loader = split.scene_loader(paths)
  assert loader.tokens[0] == token_of(1, 3)
  assert splits.resolve_split(tmp_path / "mine.yaml", paths).name == "mine"


def test_official_split_reads_navsim_checkout_and_mapping(tmp_path, paths, two_stage_root):
  devkit = tmp_path / "navsim_repo"
  mapping = [[token_of(1, 4), token_of(1, 3), [["a" * 17, "b" * 17]]]]
  sf = {
    "num_history_frames": 4,
    "num_future_frames": 8,
    "frame_interval": 1,
    "has_route": True,
    "max_scenes": None,
    "include_synthetic_scenes": True,
    "log_names": ["log_a"],
    "tokens": [token_of(1, 4), token_of(1, 3)],
    "reactive_synthetic_initial_tokens": ["a" * 17, "b" * 17],
  }
  config = _fake_devkit(devkit, "hard_two_stage", "mini", sf, mapping)
  ours = tmp_path / "ours"
  ours.mkdir()
  (ours / "hard.yaml").write_text(
    "name: hard\ndata_split: mini\nnavsim_split: hard_two_stage\ntwo_stage_folder: hard_two_stage\n"
  )
  devkit_paths = NavsimPaths(**{**paths.__dict__, "navsim_devkit_root": devkit})
  split = splits.resolve_split("hard", devkit_paths, splits_dir=ours)
  assert split.scene_filter.tokens == (token_of(1, 4), token_of(1, 3))
  assert split.two_stage_mapping.groups[0].synthetic_pairs == (("a" * 17, "b" * 17),)
  loader = split.scene_loader(devkit_paths)
  assert loader.tokens_stage_one == [token_of(1, 3), token_of(1, 4)]
  assert loader.synthetic_tokens == ["a" * 17, "b" * 17]
  assert loader.reactive_tokens_stage_two == ["a" * 17, "b" * 17]
  # NAVSIM's own files as paths or names.
  by_path = splits.resolve_split(config / "hard_two_stage.yaml", devkit_paths)
  assert by_path.data_split == "mini" and by_path.two_stage_folder == "hard_two_stage"
  by_filter = splits.resolve_split(config / "scene_filter" / "hard_two_stage.yaml", devkit_paths)
  assert by_filter.scene_filter == split.scene_filter
  by_name = splits.resolve_split("hard_two_stage", devkit_paths, splits_dir=ours)
  assert by_name.two_stage_mapping == split.two_stage_mapping


def test_split_errors(tmp_path, paths):
  with pytest.raises(SplitError, match="unknown split 'nope'.*NAVSIM_DEVKIT_ROOT"):
    splits.resolve_split("nope", paths, splits_dir=tmp_path)
  (tmp_path / "bad.yaml").write_text("data_split: mini\nscene_filter:\n  num_futur_frames: 3\n")
  with pytest.raises(SplitError, match="unknown scene filter keys"):
    splits.resolve_split("bad", paths, splits_dir=tmp_path)
  (tmp_path / "broken.yaml").write_text("data_split: [mini\n")
  with pytest.raises(SplitError, match="not valid YAML"):
    splits.resolve_split("broken", paths, splits_dir=tmp_path)
  (tmp_path / "official.yaml").write_text("data_split: test\nnavsim_split: navtest\n")
  with pytest.raises(DataRootError, match="NAVSIM_DEVKIT_ROOT is not set"):
    splits.resolve_split("official", paths, splits_dir=tmp_path)
  (tmp_path / "neg.yaml").write_text("data_split: mini\nscene_filter:\n  num_history_frames: 0\n")
  with pytest.raises(SplitError, match="num_history_frames"):
    splits.resolve_split("neg", paths, splits_dir=tmp_path)
  with pytest.raises(SplitError, match="does not exist"):
    splits.resolve_split(str(tmp_path / "absent.yaml"), paths)


@pytest.mark.parametrize("name", ["navtrain", "navtest", "navhard_two_stage", "warmup_two_stage"])
def test_repository_split_files_resolve_against_a_navsim_checkout(tmp_path, name):
  spec = yaml.safe_load((splits.SPLITS_DIR / f"{name}.yaml").read_text())
  two_stage = name.endswith("two_stage")
  sf = {
    "num_history_frames": 4,
    "num_future_frames": 8 if two_stage else 10,
    "frame_interval": 1,
    "tokens": ["0" * 16, "1" * 16],
    "include_synthetic_scenes": two_stage,
  }
  mapping = [["0" * 16, "1" * 16, [["2" * 17, "3" * 17]]]] if two_stage else None
  _fake_devkit(tmp_path, spec["navsim_split"], spec["data_split"], sf, mapping)
  split = splits.resolve_split(name, NavsimPaths(navsim_devkit_root=tmp_path))
  assert split.scene_filter.tokens == ("0" * 16, "1" * 16)
  assert split.data_split == {"navtrain": "trainval"}.get(name, "test")
  assert (split.two_stage_mapping is not None) == two_stage
  assert (split.two_stage_folder == name) if two_stage else split.two_stage_folder is None


@pytest.mark.parametrize("name", ["synthetic_train", "synthetic_test", "synthetic_hard_two_stage"])
def test_synthetic_split_files_parse(name):
  spec = yaml.safe_load((splits.SPLITS_DIR / f"{name}.yaml").read_text())
  assert spec["data_split"].startswith("synthetic_")
  assert set(spec) <= splits._OUR_KEYS
