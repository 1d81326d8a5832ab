"""Loading `get_config()` files outside absl entry points (tests, notebooks, benchmarks).

The entry points use `ml_collections.config_flags` (`--config path.py --config.a.b=value`); this
module gives the same result from Python: `load_config("configs/demo.py", ["model.d_model=32"])`.
"""

from __future__ import annotations

import ast
import importlib.util
import pathlib
from collections.abc import Sequence

import ml_collections


def load_config(
  path: str | pathlib.Path, overrides: Sequence[str] = ()
) -> ml_collections.ConfigDict:
  """Loads a config file and applies `a.b=value` overrides.

  Args:
    path: a Python file defining `get_config()`.
    overrides: strings `dotted.key=value`; values are parsed as Python literals when they parse,
      otherwise kept as strings. The key must already exist in the config.

  Returns:
    The config, unlocked for further edits.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"config file {path} not found; pass a file such as configs/demo.py")
  spec = importlib.util.spec_from_file_location(f"config_{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise AttributeError(f"config file {path} defines no get_config()")
  config = module.get_config()
  for item in overrides:
    key, sep, raw = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} is not of the form a.b=value")
    apply_override(config, key.strip(), raw.strip())
  return config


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
