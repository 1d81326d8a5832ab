"""Reading NAVSIM's pickles without executing code: numpy arrays, builtins, and stand-ins for
nuPlan/NAVSIM classes (`load_pickle`); and writing numpy-1 compatible ones (`numpy1_pickle`)."""

from __future__ import annotations

import copyreg
import io
import os
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from drivefuture_jax.data.errors import LogFileError

# ---------------------------------------------------------------------------------------------
# Pickles without arbitrary code: numpy arrays, builtins, and stand-ins for nuPlan/NAVSIM classes


class OpaqueObject:
  """Stand-in for an object of a nuPlan/NAVSIM class found in a pickle (no devkit installed).

  Attributes:
    args: positional arguments the pickle constructed it with.
    state: the state the pickle restored (usually the attribute dict).
  """

  module = ""
  qualname = ""
  args: tuple = ()
  state: Any = None

  def __new__(cls, *args: Any, **kwargs: Any) -> OpaqueObject:
    obj = super().__new__(cls)
    obj.args = args
    obj.state = None
    return obj

  def __init__(self, *args: Any, **kwargs: Any) -> None:
    self.args = args

  def __setstate__(self, state: Any) -> None:
    self.state = state

  def attribute(self, name: str, default: Any = None) -> Any:
    """An attribute from the restored state (dict, or a (dict, slots) pair), else `default`."""
    state = self.state
    if isinstance(state, tuple) and len(state) == 2:
      merged = {}
      for part in state:
        if isinstance(part, dict):
          merged.update(part)
      state = merged
    if isinstance(state, dict):
      return state.get(name, default)
    return default

  def __repr__(self) -> str:
    return f"OpaqueObject({self.module}.{self.qualname})"


_OPAQUE_MODULES = ("nuplan", "navsim", "pyquaternion")
_OPAQUE_CLASSES: dict[tuple[str, str], type] = {}
_ALLOWED_GLOBALS = {
  ("builtins", name)
  for name in (
    "object",
    "set",
    "frozenset",
    "list",
    "tuple",
    "dict",
    "complex",
    "slice",
    "bytearray",
    "range",
    "bool",
    "int",
    "float",
    "str",
    "bytes",
  )
} | {
  ("copyreg", "_reconstructor"),
  ("copyreg", "__newobj__"),
  ("collections", "OrderedDict"),
  ("collections", "defaultdict"),
  ("pathlib", "Path"),
  ("pathlib", "PosixPath"),
  ("pathlib", "PurePosixPath"),
  ("pathlib._local", "Path"),
  ("pathlib._local", "PosixPath"),
}
_NUMPY_FUNCTIONS = {"_reconstruct", "scalar", "_frombuffer"}


class _SafeUnpickler(pickle.Unpickler):
  """Unpickler that builds numpy arrays and plain containers and never calls other code."""

  def find_class(self, module: str, name: str) -> Any:
    if (module, name) in _ALLOWED_GLOBALS:
      if module == "copyreg":
        return getattr(copyreg, name)
      return super().find_class(module, name)
    top = module.split(".")[0]
    if top == "numpy":
      obj = super().find_class(module, name)
      # Arrays, dtypes and scalar types only (not e.g. np.memmap, which would open files).
      is_data_type = isinstance(obj, type) and (
        obj is np.ndarray or issubclass(obj, np.generic | np.dtype)
      )
      if is_data_type or name in _NUMPY_FUNCTIONS:
        return obj
    if top in _OPAQUE_MODULES:
      key = (module, name)
      if key not in _OPAQUE_CLASSES:
        _OPAQUE_CLASSES[key] = type(
          name.split(".")[-1], (OpaqueObject,), {"module": module, "qualname": name}
        )
      return _OPAQUE_CLASSES[key]
    raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a data pickle")


def numpy1_pickle(obj) -> bytes:
  """Pickle bytes that numpy 1.x and numpy 2.x both load (NAVSIM pins numpy 1.23/1.24).

  Used for every pickle we write in NAVSIM's formats: logs, stage-two scenes, submission.pkl.

  numpy 2 pickles its arrays and scalars by reference to `numpy._core.multiarray`, a module
  numpy 1 does not have (`ModuleNotFoundError: No module named 'numpy._core'` in NAVSIM's
  `filter_scenes`). Real OpenScene pickles name `numpy.core.multiarray`, which numpy 2 still
  resolves without a warning. Protocol 3 writes every global as a text GLOBAL opcode, so the
  module names can be rewritten in place (no length prefixes or frames to fix).

  Args:
    obj: the object to pickle.

  Returns:
    The pickle (protocol 3), every `numpy._core` global renamed to `numpy.core`.
  """
  data = pickle.dumps(obj, protocol=3)
  parts, last = [], 0
  for op, arg, pos in pickletools.genops(data):
    if op.name != "GLOBAL" or not arg.startswith("numpy._core"):
      continue
    module, name = arg.split(" ", 1)
    parts.append(data[last:pos])
    parts.append(b"c" + ("numpy.core" + module[len("numpy._core") :]).encode() + b"\n")
    parts.append(name.encode() + b"\n")
    last = pos + len(module) + len(name) + 3
  parts.append(data[last:])
  return b"".join(parts)


def load_pickle(path: str | os.PathLike, *, what: str = "log") -> Any:
  """Reads a NAVSIM data pickle without running code from it.

  Args:
    path: the pickle file.
    what: what the file is, for the error message ("log", "synthetic scene").

  Returns:
    The unpickled object; objects of nuPlan/NAVSIM classes come back as `OpaqueObject`s.

  Raises:
    LogFileError: the file is absent, truncated or not a data pickle.
  """
  path = Path(path)
  try:
    data = path.read_bytes()
  except FileNotFoundError:
    raise LogFileError(
      f"{what} file {path} does not exist: download or generate it, or check the split's data "
      "folder and OPENSCENE_DATA_ROOT"
    ) from None
  except OSError as e:
    raise LogFileError(f"{what} file {path} cannot be read ({e}): check its permissions") from e
  try:
    return _SafeUnpickler(io.BytesIO(data)).load()
  except Exception as e:  # noqa: BLE001 - a malformed pickle can raise almost anything
    raise LogFileError(
      f"{what} file {path} is not a readable pickle ({type(e).__name__}: {e}); it is truncated "
      "or corrupt: download or generate it again"
    ) from e
