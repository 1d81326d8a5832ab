"""The package's layering, checked on its import graph (docs/design.md, "Layers").

Library layers import only the layers below them and never `runs/` (the one place that reads
configs and orchestrates); the leaves (paper, geometry, progress) import none of ours; and no
module imports one of ours inside a function (the sign of a cycle worked around).
"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "drivefuture_jax"
LEAVES = {"paper", "geometry", "progress"}
ALLOWED = {
  "data": {"data"},
  "metrics": {"data", "metrics"},
  "models": {"models"},
  "diffusion": {"models", "diffusion"},
  "training": {"models", "diffusion", "training"},
  "scorer": {"data", "metrics", "models", "training", "scorer"},
  "viz": {"data", "diffusion", "metrics", "viz"},
  "runs": {"data", "metrics", "models", "diffusion", "training", "scorer", "viz", "runs"},
  "configs": set(),
  "splits": set(),
}
"""Layer -> the layers of ours it may import (besides the leaves)."""


def _modules():
  for path in sorted(PACKAGE.rglob("*.py")):
    yield path, path.relative_to(PACKAGE).parts


def _ours(node) -> list[str]:
  """The `drivefuture_jax.<first>` names an import statement brings in."""
  if isinstance(node, ast.Import):
    names = [a.name for a in node.names]
  elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
    names = (
      [node.module]
      if node.module != "drivefuture_jax"
      else [f"drivefuture_jax.{a.name}" for a in node.names]
    )
  else:
    return []
  return [n.split(".")[1] for n in names if n.startswith("drivefuture_jax.")]


def test_every_module_is_in_a_known_layer():
  for _, parts in _modules():
    top = parts[0].removesuffix(".py")
    assert top in ALLOWED or top in LEAVES or top == "__init__", f"{'/'.join(parts)}: no layer"


@pytest.mark.parametrize("layer", sorted(set(ALLOWED) | LEAVES))
def test_imports_point_down(layer):
  bad = []
  for path, parts in _modules():
    if parts[0].removesuffix(".py") != layer:
      continue
    allowed = set() if layer in LEAVES else ALLOWED[layer] | LEAVES
    for node in ast.walk(ast.parse(path.read_text())):
      for name in _ours(node):
        if name not in allowed:
          bad.append(f"{path.relative_to(PACKAGE)}:{node.lineno} imports drivefuture_jax.{name}")
  assert not bad, "\n".join(bad)


def test_no_imports_of_ours_inside_functions():
  bad = []
  for path, _ in _modules():
    for fn in ast.walk(ast.parse(path.read_text())):
      if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
        continue
      for node in ast.walk(fn):
        if _ours(node):
          bad.append(f"{path.relative_to(PACKAGE)}:{node.lineno} in {fn.name}()")
  assert not bad, "imports inside functions:\n" + "\n".join(bad)
