"""Loading configs: `get_config()` files with named variants, overrides, and a run's config.json.

The entry points use `ml_collections.config_flags` (`--config path.py[:variant]
--config.a.b=value`); this module gives the same result from Python and for the argparse entry
points: `load_config("configs/demo.py:tiny", ["model.d_model=32"])`.

A config file's `get_config(arg=None)` takes the text after the colon (big_vision's style):
`configs/demo.py:tiny` is the demo model at test size. Configs come back locked: a field that
does not exist cannot be set by mistake (`config.unlocked()` adds one on purpose).
"""

from __future__ import annotations

import ast
import importlib.resources
import importlib.util
import inspect
import json
import os
import pathlib
from collections.abc import Sequence

import ml_collections

from drivefuture_jax.training.checkpointing import CheckpointError

OVERRIDE_PREFIX = "--config."
CONFIGS_DIR = pathlib.Path(importlib.resources.files("drivefuture_jax.configs"))
"""The config files shipped with the package (configs/ of the checkout)."""


def config_file(path: str | os.PathLike) -> pathlib.Path:
  """`path` when it exists; else a shipped config of that name (`demo.py`, `configs/demo.py`)."""
  path = pathlib.Path(path)
  if path.is_file():
    return path
  shipped = CONFIGS_DIR / path.name
  if path.parent in (pathlib.Path("."), pathlib.Path("configs")) and shipped.is_file():
    return shipped
  shipped_names = sorted(p.name for p in CONFIGS_DIR.glob("*.py") if p.name != "__init__.py")
  raise FileNotFoundError(
    f"config file {path} not found; pass a file, or one of the shipped configs "
    f"{', '.join('configs/' + n for n in shipped_names)}"
  )


def split_path_and_variant(spec: str | os.PathLike) -> tuple[pathlib.Path, str | None]:
  """`"configs/demo.py:tiny"` -> (Path("configs/demo.py"), "tiny"); no colon: variant None."""
  text = os.fspath(spec)
  path, sep, variant = text.rpartition(":")
  if sep and path.endswith(".py") and variant and "/" not in variant:
    return pathlib.Path(path), variant
  return pathlib.Path(text), None


def load_config(
  spec: str | os.PathLike, overrides: Sequence[str] = ()
) -> ml_collections.ConfigDict:
  """Loads a config file (optionally `file.py:variant`) and applies `a.b=value` overrides.

  Args:
    spec: a Python file defining `get_config()` or `get_config(arg)`, with `:variant` to pass
      `arg`; `configs/NAME.py` falls back to the shipped config of that name (`config_file`).
    overrides: strings `dotted.key=value`; values are parsed as Python literals when they parse,
      otherwise kept as strings. The key must already exist in the config.

  Returns:
    The config, locked.
  """
  path, variant = split_path_and_variant(spec)
  path = config_file(path)
  module_spec = importlib.util.spec_from_file_location(f"config_{path.stem}", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise AttributeError(f"config file {path} defines no get_config()")
  if variant is None:
    config = module.get_config()
  elif inspect.signature(module.get_config).parameters:
    config = module.get_config(variant)
  else:
    raise ValueError(f"config file {path} has no variants; pass {path} without ':{variant}'")
  config.lock()
  apply_overrides(config, overrides)
  return config


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> None:
  """Applies `dotted.key=value` strings in order (see `apply_override`)."""
  for item in overrides:
    key, sep, raw = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} is not of the form a.b=value")
    apply_override(config, key.strip(), raw.strip())


def split_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
  """Separates `--config.a.b=value` arguments (returned as `a.b=value`) from the others."""
  overrides, rest = [], []
  for item in argv:
    if item.startswith(OVERRIDE_PREFIX):
      overrides.append(item[len(OVERRIDE_PREFIX) :])
    else:
      rest.append(item)
  return overrides, rest


def apply_override(config: ml_collections.ConfigDict, key: str, raw: str) -> None:
  """Sets `config[key] = raw` parsed as a literal, keeping the field's type where it has one."""
  *parents, leaf = key.split(".")
  node = config
  for name in parents:
    if name not in node:
      raise KeyError(f"config has no section {name!r} (in override {key!r})")
    node = node[name]
  if leaf not in node:
    raise KeyError(f"config has no field {key!r}; fields here: {sorted(node.keys())}")
  try:
    value = ast.literal_eval(raw)
  except (ValueError, SyntaxError):
    value = raw
  old = node[leaf]
  if isinstance(old, bool) and isinstance(value, str):
    value = value.lower() in ("1", "true", "yes")
  elif isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
    value = float(value)
  elif isinstance(old, tuple) and isinstance(value, list):
    value = tuple(value)
  node[leaf] = value


def load_run_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
  """The config a training run was trained with (`<workdir>/config.json`), locked."""
  path = pathlib.Path(workdir) / "config.json"
  if not path.is_file():
    raise CheckpointError(
      f"{path} not found: {workdir} is not a training workdir (train.py writes "
      "config.json there); pass --workdir of a run or --config"
    )
  config = ml_collections.ConfigDict(json.loads(path.read_text()))
  config.lock()
  return config
