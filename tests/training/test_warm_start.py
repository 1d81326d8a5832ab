"""merge_params on small modules: what is copied, what is new, what is unused, what is refused."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.training.warm_start import merge_params


class Old(nnx.Module):
  def __init__(self, rngs):
    self.encoder = nnx.Linear(3, 4, rngs=rngs)
    self.head = nnx.Linear(4, 2, rngs=rngs)
    self.legacy = nnx.Linear(4, 1, rngs=rngs)


class New(nnx.Module):
  def __init__(self, rngs, width=4):
    self.encoder = nnx.Linear(3, width, rngs=rngs)
    self.head = nnx.Linear(width, 2, rngs=rngs)
    self.future = nnx.Linear(width, width, rngs=rngs)


def test_matching_arrays_are_copied_and_the_rest_reported():
  old = nnx.split(Old(nnx.Rngs(0)))[1]
  new = nnx.split(New(nnx.Rngs(1)))[1]
  merged, report = merge_params(new, old)
  assert set(report.copied) == {"encoder.kernel", "encoder.bias", "head.kernel", "head.bias"}
  assert set(report.new) == {"future.kernel", "future.bias"}
  assert set(report.unused) == {"legacy.kernel", "legacy.bias"}
  np.testing.assert_array_equal(merged["encoder"]["kernel"][...], old["encoder"]["kernel"][...])
  np.testing.assert_array_equal(merged["future"]["kernel"][...], new["future"]["kernel"][...])
  # the input state is left as it was
  assert not np.array_equal(new["encoder"]["kernel"][...], old["encoder"]["kernel"][...])
  table = report.table(depth=1)
  assert "| encoder | 16 | - | - |" in table and "| future | - | 20 | - |" in table
  assert "| legacy | - | - | 5 |" in table and "| total | 26 | 20 | 5 |" in table


def test_a_source_of_other_sizes_is_refused_with_the_paths():
  old = nnx.split(Old(nnx.Rngs(0)))[1]
  wide = nnx.split(New(nnx.Rngs(1), width=8))[1]
  with pytest.raises(ValueError, match=r"encoder.kernel: source \(3, 4\) float32, new \(3, 8\)"):
    merge_params(wide, old)


def test_dtype_mismatch_is_refused():
  old = nnx.split(Old(nnx.Rngs(0)))[1]
  new = nnx.split(New(nnx.Rngs(1)))[1]
  new["head"]["bias"].set_value(jnp.zeros(2, jnp.bfloat16))
  with pytest.raises(ValueError, match="head.bias"):
    merge_params(new, old)
