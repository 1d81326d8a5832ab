"""Splits: `--split NAME` -> data folder, SceneFilter and (two-stage) stage-1/stage-2 grouping.

A split file of ours (`drivefuture_jax/splits/<name>.yaml`, package data) says:

```
name: navtest
data_split: test                    # folder under navsim_logs/ and sensor_blobs/
navsim_split: navtest               # read NAVSIM's scene_filter/<navsim_split>.yaml (+ mapping)
scene_filter_file: path.yaml        # or: a scene_filter YAML in NAVSIM's format (${VAR} expanded)
train_test_split_file: path.yaml    # optional: NAVSIM's train_test_split YAML (the mapping)
two_stage_folder: navhard_two_stage # two-stage: folder under OPENSCENE_DATA_ROOT
scene_filter: {...}                 # SceneFilter fields; they override the NAVSIM file's
reactive_all_mapping: [...]         # optional: two-stage grouping written here instead
```

A hand-written split may also be one flat file: `data_split` (+ any key above) next to NAVSIM's
SceneFilter fields at the top level, as in NAVSIM's scene_filter YAML:

```
data_split: test
num_history_frames: 4
num_future_frames: 10
frame_interval: 1
has_route: true
max_scenes: null
log_names: [2021.05.12.22.00.38_veh-35_01008_01518]
tokens: null
include_synthetic_scenes: false
synthetic_scene_tokens: null
```

Top-level fields override those of `navsim_split` / `scene_filter_file`; a field may not be given
both at the top level and under `scene_filter:`. An unknown key is refused with the accepted ones.

For NAVSIM's official splits the token and log lists stay in the user's NAVSIM checkout
(`$NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/`). A path to a YAML
file in NAVSIM's scene_filter or train_test_split format is accepted in place of a name. Hydra's
`_target_`/`_convert_` keys are ignored.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivefuture_jax.data.errors import SplitError
from drivefuture_jax.data.logs import SYNTHETIC_TOKEN_LENGTH
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.scenes import SceneFilter, SceneLoader

# Shipped inside the package (package data), so an installed copy has them too.
SPLITS_DIR = Path(__file__).resolve().parents[1] / "splits"
"""Our split files (in the source tree)."""

_FILTER_FIELDS = {f.name for f in dataclasses.fields(SceneFilter)}
_IGNORED_KEYS = {"_target_", "_convert_", "_recursive_", "all_mapping"}
_OUR_KEYS = {
  "name",
  "description",
  "data_split",
  "navsim_split",
  "scene_filter_file",
  "train_test_split_file",
  "two_stage_folder",
  "scene_filter",
  "reactive_all_mapping",
}
_VAR = re.compile(r"\$\{(\w+)\}|\$(\w+)")


@dataclasses.dataclass(frozen=True)
class TwoStageGroup:
  """One entry of `reactive_all_mapping`: a stage-1 pair and its stage-2 pairs.

  Attributes:
    original_token: stage-1 scene at t = 0.
    previous_token: stage-1 scene at t = -0.5 s.
    synthetic_pairs: (syn_now, syn_prev) stage-2 tokens, now around t = 4 s, prev 0.5 s earlier.
  """

  original_token: str
  previous_token: str
  synthetic_pairs: tuple[tuple[str, str], ...]


@dataclasses.dataclass(frozen=True)
class TwoStageMapping:
  """NAVSIM's `reactive_all_mapping` as typed groups."""

  groups: tuple[TwoStageGroup, ...]

  @classmethod
  def from_raw(cls, raw: Any, where: str) -> TwoStageMapping:
    """Parses `[[orig, prev, [[syn_now, syn_prev], ...]], ...]`.

    Raises:
      SplitError: an entry does not have that shape.
    """
    if not isinstance(raw, list):
      raise SplitError(f"{where}: reactive_all_mapping should be a list of groups")
    groups = []
    for i, entry in enumerate(raw):
      ok = (
        isinstance(entry, list | tuple) and len(entry) == 3 and isinstance(entry[2], list | tuple)
      )
      if ok:
        ok = all(isinstance(p, list | tuple) and len(p) == 2 for p in entry[2])
      if not ok:
        raise SplitError(
          f"{where}: reactive_all_mapping entry {i} is not [orig_token, prev_token, "
          "[[syn_now, syn_prev], ...]]"
        )
      pairs = tuple((str(a), str(b)) for a, b in entry[2])
      groups.append(TwoStageGroup(str(entry[0]), str(entry[1]), pairs))
    return cls(tuple(groups))

  def stage_one_tokens(self) -> tuple[str, ...]:
    """All stage-1 tokens (original and previous of every group)."""
    return tuple(t for g in self.groups for t in (g.original_token, g.previous_token))

  def stage_two_tokens(self) -> tuple[str, ...]:
    """All stage-2 tokens of every pair."""
    return tuple(t for g in self.groups for pair in g.synthetic_pairs for t in pair)

  def validate(self, scene_filter: SceneFilter | None = None) -> None:
    """Checks the grouping: 16/17-character tokens, no token in two places, and (given a filter)
    stage-1 tokens within `tokens` and stage-2 tokens within the synthetic token lists.

    Raises:
      SplitError: naming the first offending token.
    """
    seen: dict[str, str] = {}
    for g in self.groups:
      for role, token in (("stage-1", g.original_token), ("stage-1", g.previous_token)):
        if len(token) == SYNTHETIC_TOKEN_LENGTH:
          raise SplitError(f"stage-1 token {token} has the 17 characters of a synthetic token")
        if token in seen:
          raise SplitError(f"{role} token {token} appears twice in reactive_all_mapping")
        seen[token] = role
      for pair in g.synthetic_pairs:
        for token in pair:
          if len(token) != SYNTHETIC_TOKEN_LENGTH:
            raise SplitError(f"stage-2 token {token} of group {g.original_token} is not 17 chars")
          if token in seen:
            raise SplitError(f"stage-2 token {token} appears twice in reactive_all_mapping")
          seen[token] = "stage-2"
    if scene_filter is None:
      return
    if scene_filter.tokens is not None:
      unknown = set(self.stage_one_tokens()) - set(scene_filter.tokens)
      if unknown:
        raise SplitError(f"stage-1 tokens {sorted(unknown)[:3]} are not in the filter's tokens")
    listed = [
      scene_filter.synthetic_scene_tokens,
      scene_filter.reactive_synthetic_initial_tokens,
      scene_filter.non_reactive_synthetic_initial_tokens,
    ]
    if any(lst is not None for lst in listed):
      allowed = set().union(*(set(lst) for lst in listed if lst is not None))
      unknown = set(self.stage_two_tokens()) - allowed
      if unknown:
        raise SplitError(f"stage-2 tokens {sorted(unknown)[:3]} are not in the filter's lists")


@dataclasses.dataclass(frozen=True)
class Split:
  """A resolved split.

  Attributes:
    name: split name.
    data_split: folder under `navsim_logs/` and `sensor_blobs/`.
    scene_filter: the filter.
    two_stage_folder: folder of the stage-2 data under OPENSCENE_DATA_ROOT, or None.
    two_stage_mapping: `reactive_all_mapping`, or None.
    sources: the files it was read from.
  """

  name: str
  data_split: str
  scene_filter: SceneFilter
  two_stage_folder: str | None = None
  two_stage_mapping: TwoStageMapping | None = None
  sources: tuple[Path, ...] = ()

  def scene_loader(self, paths: NavsimPaths | None = None, *, sensors: bool = True) -> SceneLoader:
    """Filters the scenes of this split from the data under `paths` (default: environment).

    Args:
      paths: the data roots.
      sensors: pass the sensor folders so that images can be decoded.

    Returns:
      The loader (its `report` counts what the filter skipped).
    """
    paths = NavsimPaths.from_env() if paths is None else paths
    synthetic_dir = synthetic_sensors = None
    if self.scene_filter.include_synthetic_scenes:
      if self.two_stage_folder is None:
        raise SplitError(
          f"split {self.name} includes synthetic scenes but names no two_stage_folder: add "
          "'two_stage_folder: <folder under OPENSCENE_DATA_ROOT>' to its split file"
        )
      synthetic_dir = paths.synthetic_scenes(self.two_stage_folder)
      synthetic_sensors = paths.synthetic_sensor_blobs(self.two_stage_folder) if sensors else None
    return SceneLoader(
      log_dir=paths.navsim_logs(self.data_split),
      scene_filter=self.scene_filter,
      sensor_root=paths.sensor_blobs(self.data_split) if sensors else None,
      synthetic_scenes_dir=synthetic_dir,
      synthetic_sensor_root=synthetic_sensors,
    )


def _read_yaml(path: Path) -> dict[str, Any]:
  import yaml

  try:
    text = path.read_text()
  except FileNotFoundError:
    raise SplitError(f"split file {path} does not exist") from None
  except (OSError, UnicodeDecodeError) as e:
    raise SplitError(f"split file {path} cannot be read ({e})") from e
  try:
    data = yaml.safe_load(text)
  except yaml.YAMLError as e:
    raise SplitError(f"split file {path} is not valid YAML ({e})") from e
  if not isinstance(data, dict):
    raise SplitError(f"split file {path} should hold a mapping, got {type(data).__name__}")
  return data


def _expand(value: str, paths: NavsimPaths, base: Path) -> Path:
  env = dict(os.environ)
  named = {
    "OPENSCENE_DATA_ROOT": paths.openscene_data_root,
    "NUPLAN_MAPS_ROOT": paths.nuplan_maps_root,
    "NAVSIM_EXP_ROOT": paths.navsim_exp_root,
    "NAVSIM_DEVKIT_ROOT": paths.navsim_devkit_root,
  }
  env.update({k: str(v) for k, v in named.items() if v is not None})

  def sub(match: re.Match) -> str:
    var = match.group(1) or match.group(2)
    if var not in env:
      raise SplitError(f"{base}: {value!r} uses ${var}, which is not set: export {var}")
    return env[var]

  path = Path(_VAR.sub(sub, value)).expanduser()
  return path if path.is_absolute() else (base.parent / path)


def _unknown_keys(where: Path, unknown, accepted: set[str], what: str) -> str:
  """'{where}: unknown {what} 'x' (did you mean 'y'?), ...' for the error messages."""
  named = []
  for key in sorted(str(k) for k in unknown):
    close = difflib.get_close_matches(key, sorted(accepted), n=1, cutoff=0.7)
    named.append(repr(key) + (f" (did you mean {close[0]!r}?)" if close else ""))
  return f"{where}: unknown {what} {', '.join(named)}"


def _filter_fields(raw: Mapping[str, Any], where: Path) -> dict[str, Any]:
  unknown = set(raw) - _FILTER_FIELDS - _IGNORED_KEYS
  if unknown:
    raise SplitError(
      _unknown_keys(where, unknown, _FILTER_FIELDS, "scene filter keys")
      + f"; SceneFilter fields are: {', '.join(sorted(_FILTER_FIELDS))}"
    )
  return {k: v for k, v in raw.items() if k in _FILTER_FIELDS}


def _check_split_keys(path: Path, data: Mapping[str, Any]) -> None:
  """Refuses keys that are neither ours nor SceneFilter fields, listing the accepted ones."""
  unknown = set(data) - _OUR_KEYS - _FILTER_FIELDS - _IGNORED_KEYS
  if unknown:
    raise SplitError(
      _unknown_keys(path, unknown, _OUR_KEYS | _FILTER_FIELDS, "keys")
      + f". A split file takes: {', '.join(sorted(_OUR_KEYS))}; and NAVSIM's SceneFilter "
      f"fields, at the top level or under 'scene_filter:': {', '.join(sorted(_FILTER_FIELDS))}"
    )


def _build_filter(fields: dict[str, Any], where: Path) -> SceneFilter:
  try:
    return SceneFilter(**fields)
  except (TypeError, ValueError) as e:
    raise SplitError(f"{where}: invalid scene filter ({e})") from e


def _navsim_files(navsim_split: str, paths: NavsimPaths) -> tuple[Path, Path]:
  paths.require_devkit()
  config = paths.navsim_split_config_dir()
  return config / "scene_filter" / f"{navsim_split}.yaml", config / f"{navsim_split}.yaml"


def _from_train_test_split(path: Path, data: dict[str, Any], paths: NavsimPaths) -> Split:
  """NAVSIM's train_test_split/<name>.yaml: defaults -> scene_filter, data_split, mapping."""
  defaults = data.get("defaults") or []
  filter_name = None
  for item in defaults if isinstance(defaults, list) else []:
    if isinstance(item, dict) and "scene_filter" in item:
      filter_name = str(item["scene_filter"])
  if filter_name is None or "data_split" not in data:
    raise SplitError(
      f"{path}: a train_test_split file needs 'defaults: [scene_filter: X]' and 'data_split'"
    )
  filter_path = path.parent / "scene_filter" / f"{filter_name}.yaml"
  fields = _filter_fields(_read_yaml(filter_path), filter_path)
  scene_filter = _build_filter(fields, filter_path)
  mapping = None
  if data.get("reactive_all_mapping") is not None:
    mapping = TwoStageMapping.from_raw(data["reactive_all_mapping"], str(path))
    mapping.validate(scene_filter)
  folder = path.stem if scene_filter.include_synthetic_scenes else None
  return Split(
    path.stem, str(data["data_split"]), scene_filter, folder, mapping, (path, filter_path)
  )


def _from_navsim_scene_filter(path: Path, data: dict[str, Any], paths: NavsimPaths) -> Split:
  """NAVSIM's scene_filter/<name>.yaml; data_split from the sibling train_test_split file."""
  sibling = path.parent.parent / f"{path.stem}.yaml"
  if path.parent.name == "scene_filter" and sibling.is_file():
    split = _from_train_test_split(sibling, _read_yaml(sibling), paths)
    if split.sources[1].resolve() == path.resolve():
      return split
  _check_split_keys(path, data)
  raise SplitError(
    f"{path} holds SceneFilter fields but no 'data_split' (and is not next to the NAVSIM "
    "train_test_split file that would name it): add 'data_split: <folder under navsim_logs/>' "
    "(e.g. test, trainval) to it"
  )


def _from_ours(path: Path, data: dict[str, Any], paths: NavsimPaths) -> Split:
  """Our split file, nested (`scene_filter:`) or flat (SceneFilter fields at the top level)."""
  _check_split_keys(path, data)
  if not isinstance(data.get("data_split"), str):
    raise SplitError(
      f"{path}: 'data_split' (the folder under navsim_logs/, e.g. test or trainval) is required"
    )
  sources = [path]
  fields: dict[str, Any] = {}
  mapping_raw = mapping_where = None
  filter_file = tts_file = None
  if data.get("navsim_split"):
    filter_file, tts_file = _navsim_files(str(data["navsim_split"]), paths)
    if not filter_file.is_file():
      raise SplitError(
        f"{path}: NAVSIM's scene filter {filter_file} does not exist: check that "
        "NAVSIM_DEVKIT_ROOT is a NAVSIM checkout with this split"
      )
  if data.get("scene_filter_file"):
    filter_file = _expand(str(data["scene_filter_file"]), paths, path)
  if data.get("train_test_split_file"):
    tts_file = _expand(str(data["train_test_split_file"]), paths, path)
  if filter_file is not None:
    if not filter_file.is_file():
      raise SplitError(f"{path}: scene filter file {filter_file} does not exist")
    fields.update(_filter_fields(_read_yaml(filter_file), filter_file))
    sources.append(filter_file)
  if tts_file is not None and tts_file.is_file():
    tts = _read_yaml(tts_file)
    mapping_raw, mapping_where = tts.get("reactive_all_mapping"), tts_file
    sources.append(tts_file)
  elif data.get("train_test_split_file"):
    raise SplitError(f"{path}: train_test_split file {tts_file} does not exist")
  inline = data.get("scene_filter") or {}
  if not isinstance(inline, dict):
    raise SplitError(f"{path}: 'scene_filter' should be a mapping of SceneFilter fields")
  nested = _filter_fields(inline, path)
  flat = {k: v for k, v in data.items() if k in _FILTER_FIELDS}
  twice = sorted(set(nested) & set(flat))
  if twice:
    raise SplitError(
      f"{path}: {', '.join(twice)} given both at the top level and under 'scene_filter:': keep one"
    )
  fields.update(nested)
  fields.update(flat)
  scene_filter = _build_filter(fields, path)
  if data.get("reactive_all_mapping") is not None:
    if mapping_raw is not None:
      raise SplitError(
        f"{path}: reactive_all_mapping is given here and in {mapping_where}: keep one"
      )
    mapping_raw, mapping_where = data["reactive_all_mapping"], path
  mapping = None
  if mapping_raw is not None:
    mapping = TwoStageMapping.from_raw(mapping_raw, str(mapping_where))
    mapping.validate(scene_filter)
  return Split(
    name=str(data.get("name") or path.stem),
    data_split=data["data_split"],
    scene_filter=scene_filter,
    two_stage_folder=data.get("two_stage_folder"),
    two_stage_mapping=mapping,
    sources=tuple(sources),
  )


def load_split_file(path: str | os.PathLike, paths: NavsimPaths | None = None) -> Split:
  """Reads a split file: ours (nested or flat), NAVSIM's train_test_split format, or NAVSIM's
  scene_filter format.

  Raises:
    SplitError: the file is missing or malformed, or a file it names is.
  """
  path = Path(path)
  paths = NavsimPaths.from_env() if paths is None else paths
  data = _read_yaml(path)
  if "data_split" in data and "defaults" in data:
    return _from_train_test_split(path, data, paths)
  if set(data) & _FILTER_FIELDS and not set(data) & _OUR_KEYS:
    return _from_navsim_scene_filter(path, data, paths)
  return _from_ours(path, data, paths)


def available_splits(splits_dir: Path = SPLITS_DIR) -> list[str]:
  """Names of our split files."""
  return sorted(p.stem for p in splits_dir.glob("*.yaml")) if splits_dir.is_dir() else []


def resolve_split(
  name_or_path: str | os.PathLike,
  paths: NavsimPaths | None = None,
  *,
  splits_dir: Path = SPLITS_DIR,
) -> Split:
  """Resolves `--split`: a split name of ours, a NAVSIM split name, or a YAML path.

  Order: an existing file path; `<splits_dir>/<name>.yaml`; NAVSIM's
  `train_test_split/<name>.yaml` in `$NAVSIM_DEVKIT_ROOT`.

  Args:
    name_or_path: e.g. "navtest", "synthetic_train", or "/path/to/filter.yaml".
    paths: data roots (default: environment).
    splits_dir: folder of our split files.

  Returns:
    The split.

  Raises:
    SplitError: nothing matches, or the file is malformed.
  """
  paths = NavsimPaths.from_env() if paths is None else paths
  text = os.fspath(name_or_path)
  candidate = Path(text).expanduser()
  if candidate.is_file():
    return load_split_file(candidate, paths)
  if text.endswith((".yaml", ".yml")) or os.sep in text:
    raise SplitError(f"split file {candidate} does not exist")
  ours = splits_dir / f"{text}.yaml"
  if ours.is_file():
    return load_split_file(ours, paths)
  if paths.navsim_devkit_root is not None:
    navsim = paths.navsim_split_config_dir() / f"{text}.yaml"
    if navsim.is_file():
      return load_split_file(navsim, paths)
  raise SplitError(
    f"unknown split {text!r}: ours are {available_splits(splits_dir)}"
    + ("" if paths.navsim_devkit_root else "; set NAVSIM_DEVKIT_ROOT to use NAVSIM's other splits")
    + "; or pass a path to a split YAML file"
  )
