"""Devices and sharding: one `data` mesh axis over every device of every process.

The same code runs on one CPU, one GPU, many devices and many hosts: the global batch is sharded
on `data`, parameters and optimizer state are replicated.
"""

from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True, kw_only=True)
class BatchSizes:
  """Samples per step, as the paper's multi-GPU setup counts them.

  `train.batch_size` is per device (NAVSIM's Lightning setup, and the paper's "batch size 16
  per step" on 8 GPUs); gradient accumulation averages `grad_accum` micro-batches per update.
  """

  per_device: int
  devices: int
  processes: int
  grad_accum: int

  def __post_init__(self):
    if min(self.per_device, self.devices, self.processes, self.grad_accum) < 1:
      raise ValueError(f"batch sizes and counts must be >= 1: {self}")

  @property
  def global_batch(self) -> int:
    """Samples of one micro-step over all devices."""
    return self.per_device * self.devices

  @property
  def per_process(self) -> int:
    return self.global_batch // self.processes

  @property
  def update_batch(self) -> int:
    """Samples behind one optimizer update."""
    return self.global_batch * self.grad_accum

  def describe(self) -> str:
    return (
      f"batch {self.per_device} per device x {self.devices} devices ({self.processes} "
      f"processes) x {self.grad_accum} accumulation = {self.update_batch} per update"
    )


def batch_sizes(per_device: int, grad_accum: int, mesh: Mesh) -> BatchSizes:
  """The batch sizes of `train.batch_size` (per device) on `mesh`."""
  return BatchSizes(
    per_device=int(per_device),
    devices=int(mesh.devices.size),
    processes=jax.process_count(),
    grad_accum=int(grad_accum),
  )
