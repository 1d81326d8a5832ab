"""The data-parallel path: 4 forced CPU devices give the loss and parameters of 1 device."""

import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow

SCRIPT = textwrap.dedent(
  """
  import dataclasses, tempfile, sys
  import jax, numpy as np
  sys.path.insert(0, %r)
  from tests.conftest import random_batch, tiny_config
  from drivefuture_jax.training import mesh as mesh_lib
  from drivefuture_jax.runs.training import train_on
  from drivefuture_jax.training.loop import ArrayTrainData
  from drivefuture_jax.training.logging import read_metrics
  assert jax.device_count() == 4, jax.devices()
  # SGD: parameters are then linear in the gradients, so float tolerance applies to them too
  # (Adam turns float noise in gradients that are zero in exact arithmetic, such as key
  # biases, into steps of up to the learning rate).
  def config_for(devices):
    # train.batch_size is per device: 4 x 1 and 1 x 4 are the same global batch.
    return tiny_config([f"train.batch_size={4 // devices}", "train.epochs=1",
                        "train.log_every=1", "train.optimizer='sgd'"])
  batch = random_batch(config_for(1), 8, seed=1)
  arrays = {f.name: np.asarray(getattr(batch, f.name)) for f in dataclasses.fields(batch)}
  make = lambda sharding, bs: ArrayTrainData(arrays, sharding, bs, seed=0)
  out = {}
  for n in (1, 4):
    config = config_for(n)
    workdir = tempfile.mkdtemp()
    mesh = mesh_lib.make_mesh(jax.devices()[:n])
    res = train_on(config, workdir, make, mesh=mesh, progress=False, max_steps=2)
    assert len(res.state.params["planner"]["action_out"]["kernel"][...].sharding.device_set) == n
    out[n] = (res.state.params, [r["loss"] for r in read_metrics(workdir)])
  np.testing.assert_allclose(out[1][1], out[4][1], rtol=1e-5)
  for a, b in zip(jax.tree.leaves(out[1][0]), jax.tree.leaves(out[4][0]), strict=True):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  print("OK", out[1][1], out[4][1])
  """
) % str(ROOT)


def test_four_devices_match_one_device():
  env = {
    "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
    "JAX_PLATFORMS": "cpu",
    "PATH": "/usr/bin:/bin",
  }
  res = subprocess.run(
    [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900, cwd=ROOT
  )
  assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
  assert "OK" in res.stdout
