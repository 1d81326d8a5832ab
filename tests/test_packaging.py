"""What `pip install .` ships: every package of the tree, the configs and the split files."""

import pathlib
import tomllib

from drivefuture_jax.data.splits import SPLITS_DIR
from drivefuture_jax.runs.configs import CONFIGS_DIR

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_every_package_of_the_tree_is_listed_in_pyproject():
  listed = set(
    tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
  )
  found = {
    ".".join(p.parent.relative_to(ROOT).parts)
    for p in (ROOT / "drivefuture_jax").rglob("__init__.py")
  }
  assert found | {"drivefuture_jax.configs"} == listed


def test_configs_and_splits_are_package_data():
  assert {p.name for p in CONFIGS_DIR.glob("*.py")} >= {"navtrain.py", "demo.py", "__init__.py"}
  assert (SPLITS_DIR / "navtest.yaml").is_file()
  data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
  assert data["package-dir"]["drivefuture_jax.configs"] == "configs"
  assert "splits/*.yaml" in data["package-data"]["drivefuture_jax"]
