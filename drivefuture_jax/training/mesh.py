"""Devices and sharding: one `data` mesh axis over every device of every process.

The same code runs on one CPU, one GPU, many devices and many hosts: the global batch is sharded
on `data`, parameters and optimizer state are replicated.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"

_COORDINATOR_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def _env_int(name: str) -> int | None:
  raw = os.environ.get(name)
  if raw is None or raw == "":
    return None
  try:
    return int(raw)
  except ValueError:
    raise ValueError(f"{name}={raw!r} is not an integer") from None


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when launched on several processes. Returns whether.

  Two launches are understood: SLURM with several tasks (jax reads SLURM's own variables), and a
  hand launch with `JAX_COORDINATOR_ADDRESS=host:port` plus `JAX_NUM_PROCESSES` and
  `JAX_PROCESS_ID` on every process (jax itself reads only the address).
  """
  coordinator = next((os.environ[v] for v in _COORDINATOR_ENV if os.environ.get(v)), None)
  slurm = (_env_int("SLURM_NTASKS") or 1) > 1
  if not (coordinator or slurm):
    return False
  if jax.distributed.is_initialized():
    return True
  kwargs = {}
  if coordinator:
    count, index = _env_int("JAX_NUM_PROCESSES"), _env_int("JAX_PROCESS_ID")
    if (count is None or index is None) and not slurm:
      raise ValueError(
        f"JAX_COORDINATOR_ADDRESS={coordinator} is set but JAX_NUM_PROCESSES and JAX_PROCESS_ID "
        "are not: set both on every process (for example JAX_NUM_PROCESSES=2 and "
        "JAX_PROCESS_ID=0 on the first, 1 on the second)"
      )
    if count is not None and index is not None and not 0 <= index < count:
      raise ValueError(f"JAX_PROCESS_ID={index} is not in [0, JAX_NUM_PROCESSES={count})")
    kwargs = dict(coordinator_address=coordinator, num_processes=count, process_id=index)
  jax.distributed.initialize(**kwargs)
  return True


def make_mesh(devices=None) -> Mesh:
  """A 1-D mesh over all devices with axis `data`."""
  devices = np.asarray(jax.devices() if devices is None else devices)
  return Mesh(devices.reshape(-1), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over `data`."""
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def check_global_batch(global_batch: int, mesh: Mesh) -> int:
  """The per-process batch, after checking that the global batch divides over the devices."""
  n = mesh.devices.size
  if global_batch % n:
    raise ValueError(
      f"global batch {global_batch} does not divide over {n} devices; set "
      f"--config.train.batch_size to a multiple of {n}"
    )
  return global_batch // jax.process_count()
