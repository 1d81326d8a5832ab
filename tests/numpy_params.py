"""Parameters of a tiny model drawn in numpy over `nnx.eval_shape`: no initialiser compiles.

Running the real initialisers eagerly costs about a second per layer on CPU; tests that check
equations against numpy need parameters, not initialisation (those that test initialisation
build the module for real).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


def numpy_params(
  make: Callable[[], nnx.Module],
  *,
  seed: int = 0,
  kernel_gain: float = 1.0,
  scale_noise: float = 0.1,
  other: float = 0.1,
  named: Mapping[str, float] | None = None,
) -> tuple[nnx.GraphDef, nnx.State]:
  """(graphdef, params) of `make()` with every parameter drawn from one numpy generator.

  Kernels are N(0, kernel_gain^2 / fan_in) (fan_in: all axes but the last), norm scales
  1 + scale_noise N(0, 1), a parameter named in `named` N(0, named[name]^2), any other
  other * N(0, 1): small and nonzero, so a reference checks every parameter.
  """
  graphdef, abstract = nnx.split(nnx.eval_shape(make))
  rng = np.random.default_rng(seed)
  named = dict(named or {})

  def fill(path, leaf):
    name = [k.key for k in path if isinstance(k, jax.tree_util.DictKey)][-1]
    noise = rng.standard_normal(leaf.shape).astype(np.float32)
    if name == "kernel":
      return jnp.asarray(noise * (kernel_gain / np.sqrt(np.prod(leaf.shape[:-1]))))
    if name == "scale":
      return jnp.asarray(1.0 + scale_noise * noise)
    return jnp.asarray(named.get(name, other) * noise)

  return graphdef, jax.tree_util.tree_map_with_path(fill, abstract)
