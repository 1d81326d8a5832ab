"""The data roots NAVSIM's documentation asks for (OPENSCENE_DATA_ROOT, NUPLAN_MAPS_ROOT,
NAVSIM_EXP_ROOT, NAVSIM_DEVKIT_ROOT), read once from the environment."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path

from drivefuture_jax.data.errors import DataRootError

ENV_OPENSCENE_DATA_ROOT = "OPENSCENE_DATA_ROOT"
ENV_NUPLAN_MAPS_ROOT = "NUPLAN_MAPS_ROOT"
ENV_NAVSIM_EXP_ROOT = "NAVSIM_EXP_ROOT"
ENV_NAVSIM_DEVKIT_ROOT = "NAVSIM_DEVKIT_ROOT"

# ---------------------------------------------------------------------------------------------
# Data roots


def _env_path(environ: Mapping[str, str], name: str) -> Path | None:
  value = environ.get(name)
  return Path(value).expanduser() if value else None


@dataclasses.dataclass(frozen=True)
class NavsimPaths:
  """The data roots NAVSIM's documentation asks for, read once from the environment.

  Any root may be unset; the accessors raise `DataRootError` naming the variable and what to set
  it to when a path below an unset or absent root is asked for.

  Attributes:
    openscene_data_root: `$OPENSCENE_DATA_ROOT` (navsim_logs/, sensor_blobs/, *_two_stage/).
    nuplan_maps_root: `$NUPLAN_MAPS_ROOT` (nuplan-maps-v1.0.json, <location>/<version>/map.gpkg).
    navsim_exp_root: `$NAVSIM_EXP_ROOT` (metric and training caches, evaluation outputs).
    navsim_devkit_root: `$NAVSIM_DEVKIT_ROOT` (a NAVSIM checkout; official split files).
  """

  openscene_data_root: Path | None = None
  nuplan_maps_root: Path | None = None
  navsim_exp_root: Path | None = None
  navsim_devkit_root: Path | None = None

  @classmethod
  def from_env(cls, environ: Mapping[str, str] | None = None) -> NavsimPaths:
    """Reads the four roots from `environ` (default `os.environ`); unset ones stay None."""
    env = os.environ if environ is None else environ
    return cls(
      openscene_data_root=_env_path(env, ENV_OPENSCENE_DATA_ROOT),
      nuplan_maps_root=_env_path(env, ENV_NUPLAN_MAPS_ROOT),
      navsim_exp_root=_env_path(env, ENV_NAVSIM_EXP_ROOT),
      navsim_devkit_root=_env_path(env, ENV_NAVSIM_DEVKIT_ROOT),
    )

  @classmethod
  def of_world(cls, root: str | os.PathLike, exp: str | os.PathLike | None = None) -> NavsimPaths:
    """The roots of a world laid out as the synthetic generator writes one: root/openscene,
    root/maps and root/exp (or `exp`)."""
    root = Path(root)
    return cls(
      openscene_data_root=root / "openscene",
      nuplan_maps_root=root / "maps",
      navsim_exp_root=Path(exp) if exp is not None else root / "exp",
    )

  def environment(self) -> dict[str, str]:
    """The environment variables that `from_env` reads back as these roots (set ones only)."""
    pairs = (
      (ENV_OPENSCENE_DATA_ROOT, self.openscene_data_root),
      (ENV_NUPLAN_MAPS_ROOT, self.nuplan_maps_root),
      (ENV_NAVSIM_EXP_ROOT, self.navsim_exp_root),
      (ENV_NAVSIM_DEVKIT_ROOT, self.navsim_devkit_root),
    )
    return {name: str(path) for name, path in pairs if path is not None}

  @staticmethod
  def _require(root: Path | None, variable: str, what: str) -> Path:
    if root is None:
      raise DataRootError(f"{variable} is not set: export {variable}=<{what}>")
    if not root.is_dir():
      raise DataRootError(f"{variable}={root} is not a folder: point {variable} at {what}")
    return root

  def require_openscene(self) -> Path:
    """Returns `$OPENSCENE_DATA_ROOT`, checked to be a folder."""
    return self._require(
      self.openscene_data_root,
      ENV_OPENSCENE_DATA_ROOT,
      "the folder holding navsim_logs/ and sensor_blobs/",
    )

  def require_maps(self) -> Path:
    """Returns `$NUPLAN_MAPS_ROOT`, checked to be a folder."""
    return self._require(
      self.nuplan_maps_root,
      ENV_NUPLAN_MAPS_ROOT,
      "the nuPlan maps folder holding nuplan-maps-v1.0.json",
    )

  def require_exp(self) -> Path:
    """Returns `$NAVSIM_EXP_ROOT`, created if it does not exist yet (outputs go there)."""
    if self.navsim_exp_root is None:
      raise DataRootError(
        f"{ENV_NAVSIM_EXP_ROOT} is not set: export {ENV_NAVSIM_EXP_ROOT}=<a writable folder for "
        "caches and evaluation outputs>"
      )
    self.navsim_exp_root.mkdir(parents=True, exist_ok=True)
    return self.navsim_exp_root

  def require_devkit(self) -> Path:
    """Returns `$NAVSIM_DEVKIT_ROOT`, checked to hold NAVSIM's split configuration."""
    root = self._require(
      self.navsim_devkit_root, ENV_NAVSIM_DEVKIT_ROOT, "a checkout of the NAVSIM repository"
    )
    if not self.navsim_split_config_dir().is_dir():
      raise DataRootError(
        f"{ENV_NAVSIM_DEVKIT_ROOT}={root} has no {self.navsim_split_config_dir()}: point "
        f"{ENV_NAVSIM_DEVKIT_ROOT} at the root of a NAVSIM checkout (the folder holding navsim/)"
      )
    return root

  def navsim_split_config_dir(self) -> Path:
    """NAVSIM's `train_test_split` config folder inside `$NAVSIM_DEVKIT_ROOT`."""
    root = self.navsim_devkit_root or Path(f"${ENV_NAVSIM_DEVKIT_ROOT}")
    return root / "navsim" / "planning" / "script" / "config" / "common" / "train_test_split"

  def _existing(self, path: Path, what: str) -> Path:
    if not path.is_dir():
      raise DataRootError(
        f"{path} does not exist: download or generate {what} there, or point "
        f"{ENV_OPENSCENE_DATA_ROOT} at the folder that holds it"
      )
    return path

  def navsim_logs(self, data_split: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/navsim_logs/<data_split>`, checked to exist."""
    path = self.require_openscene() / "navsim_logs" / data_split
    return self._existing(path, f"the {data_split!r} log pickles")

  def sensor_blobs(self, data_split: str, *, must_exist: bool = False) -> Path:
    """`$OPENSCENE_DATA_ROOT/sensor_blobs/<data_split>` (checked only when `must_exist`)."""
    path = self.require_openscene() / "sensor_blobs" / data_split
    return self._existing(path, f"the {data_split!r} sensor blobs") if must_exist else path

  def two_stage_root(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>` of a two-stage split (e.g. navhard_two_stage)."""
    return self._existing(self.require_openscene() / folder, f"the {folder!r} two-stage data")

  def synthetic_scenes(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>/synthetic_scene_pickles`, checked to exist."""
    path = self.two_stage_root(folder) / "synthetic_scene_pickles"
    return self._existing(path, f"the {folder!r} synthetic scene pickles")

  def synthetic_sensor_blobs(self, folder: str) -> Path:
    """`$OPENSCENE_DATA_ROOT/<folder>/sensor_blobs` (images of the synthetic scenes)."""
    return self.require_openscene() / folder / "sensor_blobs"

  def metric_cache(self) -> Path:
    """`$NAVSIM_EXP_ROOT/metric_cache`."""
    return self.require_exp() / "metric_cache"

  def training_cache(self) -> Path:
    """`$NAVSIM_EXP_ROOT/training_cache`."""
    return self.require_exp() / "training_cache"
