"""Two processes on one machine form one jax job, launched as SLURM does or by hand."""

import os
import random
import socket
import subprocess
import sys
import textwrap

import pytest

from drivefuture_jax.training import mesh as mesh_lib
from tests.conftest import ROOT

pytestmark = pytest.mark.slow

WORKER = textwrap.dedent(
  """
  import sys
  import numpy as np
  import jax
  from jax.experimental import multihost_utils
  sys.path.insert(0, %r)
  from drivefuture_jax.training import mesh as mesh_lib
  assert mesh_lib.maybe_initialize_distributed()
  ids = multihost_utils.process_allgather(np.array([jax.process_index()]))
  print("JOB", jax.process_count(), jax.process_index(), sorted(ids.reshape(-1).tolist()))
  """
) % str(ROOT)


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _base_env() -> dict:
  env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "JAX_"))}
  env.pop("COORDINATOR_ADDRESS", None)
  return {**env, "JAX_PLATFORMS": "cpu"}


def _run_pair(envs: list[dict]) -> list[str]:
  procs = [
    subprocess.Popen(
      [sys.executable, "-c", WORKER],
      env=env,
      cwd=ROOT,
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
    )
    for env in envs
  ]
  outs = []
  try:
    for p in procs:
      outs.append(p.communicate(timeout=240)[0])
  finally:
    for p in procs:
      p.kill()
  for p, out in zip(procs, outs, strict=True):
    assert p.returncode == 0, out[-3000:]
  return [next(line for line in out.splitlines() if line.startswith("JOB")) for out in outs]


def test_hand_launch_with_coordinator_address_and_process_variables():
  address = f"127.0.0.1:{_free_port()}"
  envs = [
    {
      **_base_env(),
      "JAX_COORDINATOR_ADDRESS": address,
      "JAX_NUM_PROCESSES": "2",
      "JAX_PROCESS_ID": str(i),
    }
    for i in range(2)
  ]
  assert _run_pair(envs) == ["JOB 2 0 [0, 1]", "JOB 2 1 [0, 1]"]


def test_slurm_launch():
  job = random.randrange(10_000, 20_000)  # jax derives the coordinator port from the job id
  envs = [
    {
      **_base_env(),
      "SLURM_JOB_ID": str(job),
      "SLURM_NTASKS": "2",
      "SLURM_PROCID": str(i),
      "SLURM_LOCALID": str(i),
      "SLURM_STEP_NODELIST": "localhost",
      "SLURM_STEP_NUM_NODES": "1",
    }
    for i in range(2)
  ]
  assert _run_pair(envs) == ["JOB 2 0 [0, 1]", "JOB 2 1 [0, 1]"]


def test_a_coordinator_without_the_process_variables_is_a_clear_error(monkeypatch):
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1")
  monkeypatch.delenv("SLURM_NTASKS", raising=False)
  monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
  with pytest.raises(ValueError, match="JAX_NUM_PROCESSES and JAX_PROCESS_ID"):
    mesh_lib.maybe_initialize_distributed()
  monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
  monkeypatch.setenv("JAX_PROCESS_ID", "two")
  with pytest.raises(ValueError, match="JAX_PROCESS_ID='two' is not an integer"):
    mesh_lib.maybe_initialize_distributed()
  monkeypatch.setenv("JAX_PROCESS_ID", "2")
  with pytest.raises(ValueError, match=r"not in \[0, JAX_NUM_PROCESSES=2\)"):
    mesh_lib.maybe_initialize_distributed()
