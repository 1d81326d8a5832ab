"""Meshes and batch sizes: `train.batch_size` is per device, as in the paper's 8-GPU setup."""

import jax
import numpy as np
import pytest

from drivefuture_jax.runs.configs import load_config
from drivefuture_jax.training import mesh as mesh_lib
from tests.conftest import ROOT


def test_navtrain_update_batch_is_the_papers_640_on_8_devices():
  t = load_config(ROOT / "configs" / "navtrain.py").train
  one = mesh_lib.BatchSizes(
    per_device=t.batch_size, devices=1, processes=1, grad_accum=t.grad_accum
  )
  eight = mesh_lib.BatchSizes(
    per_device=t.batch_size, devices=8, processes=1, grad_accum=t.grad_accum
  )
  assert (one.global_batch, one.update_batch) == (16, 80)
  assert (eight.global_batch, eight.update_batch, eight.per_process) == (128, 640, 128)
  assert eight.describe() == (
    "batch 16 per device x 8 devices (1 processes) x 5 accumulation = 640 per update"
  )
  two_hosts = mesh_lib.BatchSizes(per_device=16, devices=8, processes=2, grad_accum=5)
  assert two_hosts.per_process == 64


def test_batch_sizes_of_a_mesh_and_bad_values():
  mesh = mesh_lib.make_mesh()
  sizes = mesh_lib.batch_sizes(3, 2, mesh)
  assert sizes.devices == jax.device_count() and sizes.global_batch == 3 * jax.device_count()
  with pytest.raises(ValueError, match=">= 1"):
    mesh_lib.BatchSizes(per_device=0, devices=1, processes=1, grad_accum=1)


def test_mesh_shards_the_batch_and_replicates_parameters():
  mesh = mesh_lib.make_mesh()
  x = jax.device_put(np.arange(4.0 * jax.device_count()), mesh_lib.batch_sharding(mesh))
  assert x.sharding.spec == jax.sharding.PartitionSpec(mesh_lib.DATA_AXIS)
  y = jax.device_put(np.ones(3), mesh_lib.replicated(mesh))
  assert y.sharding.is_fully_replicated
