"""One synthetic world per session, read by the generator, traffic, world, lidar and writer
tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivefuture_jax.data import synthetic
from tests.data.synthetic.world_files import FRAMES, SIZE


@pytest.fixture(scope="session")
def world_root(tmp_path_factory) -> Path:
  """2 logs + 1 hard log (2 two-stage groups of 2 pairs) at SIZE, FRAMES frames a log."""
  out = tmp_path_factory.mktemp("synthetic")
  summary = synthetic.generate(
    out,
    num_logs=2,
    seed=3,
    image_size=SIZE,
    frames_per_log=FRAMES,
    groups_per_log=2,
    pairs_per_group=2,
  )
  assert summary["logs"] == {"synthetic_train": 1, "synthetic_test": 1, "synthetic_hard": 1}
  return out
