"""Pretrained image backbones from PyTorch checkpoints, read without torch and without running code.

Two parts:

* `read_torch_checkpoint(path)`: the object a `torch.save` file holds, every tensor as a numpy
  array. Reads the zip format (torch >= 1.6: `<archive>/data.pkl` and one record
  `<archive>/data/<key>` per storage) and the legacy format (consecutive pickles, storages
  appended raw). The pickles go through a restricted unpickler that resolves only the globals a
  file of tensors and plain containers needs (`ALLOWED_GLOBALS`, each mapped to a function of ours,
  never to torch's); any other global, the way a pickle runs code, is refused with
  `CheckpointError` naming the file and the global, before anything is called.
* `load_backbone_weights(backbone, path, fmt)`: a checkpoint's trunk into our `VoVNet` or `ResNet`
  (backbones.py) in place: conv kernels OIHW -> HWIO, batch norms folded into the per-channel
  affine of `FrozenBatchNorm` (`FrozenBatchNorm.fold`, epsilon 1e-5 as PyTorch's and
  detectron2's batch norms), and a `BackboneLoadReport` of what was loaded, filled, missing and
  unused. A tensor whose shape does not fit is an error naming it, both shapes and the fix.

Formats (the names each checkpoint family gives its tensors):

  "timm"  timm's `resnet34` (torchvision's resnet34 has the same names) into `ResNet`; timm's
          `ese_vovnet99b` into `VoVNet`. timm builds eSE only in the last block of each stage,
          ours (as DD3D's) in every block: the other blocks' eSE is set to the identity
          (fc weight 0, bias 3: hard_sigmoid(3) = 1 exactly), so the outputs equal timm's.
  "dd3d"  vovnet-detectron2's V2-99 names (`stem.stem_1/conv.weight`,
          `stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight`, `...OSA2_1_concat/norm.running_var`,
          `...ese.fc.weight`), as DD3D's `dd3d_det_final.pth` holds them under
          `backbone.bottom_up.`, into `VoVNet`. DD3D trains on BGR images (INPUT.FORMAT BGR with
          ImageNet mean/std in BGR order), so the stem kernel's input channels are reversed for
          our RGB input; the normalisation is otherwise the same as ours.
  "auto"  "dd3d" when the file has a `stem.stem_1/conv.weight`, else "timm".

The trunk may sit under any prefix (`backbone.bottom_up.`, `module.`, `img_backbone.`): it is found
from one tensor name of the format; tensors outside it (FPN, heads, a classifier) are reported
as unused. Outputs equal the PyTorch models' for image sizes divisible by 32; for other sizes our
ceil-mode max pool keeps one more edge window than PyTorch's (backbones.max_pool_3x3_s2).
"""

from __future__ import annotations

import codecs
import collections
import dataclasses
import os
import pathlib
import pickle
import zipfile
from collections.abc import Iterator
from typing import Any

import jax.numpy as jnp
import ml_dtypes
import numpy as np
from flax import nnx, traverse_util

from drivefuture_jax.models.backbones import FrozenBatchNorm, ResNet, VoVNet

FORMATS = ("auto", "timm", "dd3d")

# The storage classes of torch.save files and their element types.
STORAGE_DTYPES: dict[str, np.dtype] = {
  "DoubleStorage": np.dtype(np.float64),
  "FloatStorage": np.dtype(np.float32),
  "HalfStorage": np.dtype(np.float16),
  "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
  "LongStorage": np.dtype(np.int64),
  "IntStorage": np.dtype(np.int32),
  "ShortStorage": np.dtype(np.int16),
  "CharStorage": np.dtype(np.int8),
  "ByteStorage": np.dtype(np.uint8),
  "BoolStorage": np.dtype(np.bool_),
  "UntypedStorage": np.dtype(np.uint8),
}

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


class CheckpointError(ValueError):
  """A checkpoint file that cannot be read safely, or does not fit the backbone."""


# ----------------------------------------------------------------------------- reader


@dataclasses.dataclass
class _Storage:
  """One storage of a checkpoint: a flat array filled from the file once its bytes are read."""

  key: str
  dtype: np.dtype
  numel: int
  array: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class _StorageType:
  """What the unpickler gives for a global like `torch.FloatStorage`."""

  name: str
  dtype: np.dtype


@dataclasses.dataclass(frozen=True)
class _TensorRef:
  """A tensor before its storage's bytes are read: a strided view of the storage."""

  storage: _Storage
  offset: int
  size: tuple[int, ...]
  stride: tuple[int, ...]


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored) -> _TensorRef:
  """torch._utils._rebuild_tensor(_v2): (storage, offset, size, stride, requires_grad, hooks)."""
  if not isinstance(storage, _Storage):
    raise CheckpointError(f"a tensor's storage is {type(storage).__name__}, not a storage")
  return _TensorRef(storage, int(storage_offset), tuple(map(int, size)), tuple(map(int, stride)))


def _rebuild_parameter(data, *_ignored):
  """torch._utils._rebuild_parameter(_with_state): an nn.Parameter is its tensor here."""
  return data


def _encode(text, encoding="utf-8", errors="strict") -> bytes:
  """_codecs.encode as protocol-2 pickles use it for bytes: text to bytes, nothing else."""
  if not isinstance(text, str):
    raise CheckpointError(f"_codecs.encode of {type(text).__name__}, expected str")
  return codecs.encode(text, encoding, errors)


def _torch_size(dims=()) -> tuple[int, ...]:
  """torch.Size: a tuple of ints."""
  return tuple(int(d) for d in dims)


ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
  ("collections", "OrderedDict"): collections.OrderedDict,
  ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
  ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
  ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
  ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
  ("torch", "Size"): _torch_size,
  ("_codecs", "encode"): _encode,
  **{("torch", name): _StorageType(name, dtype) for name, dtype in STORAGE_DTYPES.items()},
  **{("torch.storage", name): _StorageType(name, dtype) for name, dtype in STORAGE_DTYPES.items()},
}
"""(module, name) of every global a checkpoint may name -> what the unpickler gives for it."""


class _RestrictedUnpickler(pickle.Unpickler):
  """Resolves only `ALLOWED_GLOBALS`; storages become `_Storage`s, filled by the caller."""

  def __init__(self, file, source: str, storages: dict[str, _Storage]):
    super().__init__(file)
    self._source = source
    self._storages = storages

  def find_class(self, module: str, name: str):
    try:
      return ALLOWED_GLOBALS[(module, name)]
    except KeyError:
      raise CheckpointError(
        f"{self._source}: refusing the pickled global {module}.{name}: a checkpoint read here "
        "may hold only tensors and plain containers (dicts, lists, numbers, strings), and "
        "loading this one would run code. If you trust the file, re-save just its state dict "
        "with torch: torch.save(torch.load(path)['model'], 'weights.pth') (or "
        "model.state_dict())"
      ) from None

  def persistent_load(self, pid):
    if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
      raise CheckpointError(f"{self._source}: unknown persistent id {pid!r:.80}")
    storage_type, key, _location, numel = pid[1:5]
    if len(pid) > 5 and pid[5] is not None:
      raise CheckpointError(
        f"{self._source}: storage {key} is a view of another storage (torch < 0.4 files); "
        "re-save the file with a recent torch"
      )
    if not isinstance(storage_type, _StorageType):
      raise CheckpointError(f"{self._source}: storage {key} has type {storage_type!r:.80}")
    key = str(key)
    if key not in self._storages:
      self._storages[key] = _Storage(key, storage_type.dtype, int(numel))
    return self._storages[key]


def _flat_array(raw: bytes, storage: _Storage, little_endian: bool, what: str) -> np.ndarray:
  dtype = storage.dtype.newbyteorder("<" if little_endian else ">")
  need = storage.numel * dtype.itemsize
  if len(raw) < need:
    raise CheckpointError(
      f"{what}: storage {storage.key} has {len(raw)} bytes, {need} expected "
      f"({storage.numel} x {storage.dtype}): the file is truncated"
    )
  arr = np.frombuffer(raw, dtype=dtype, count=storage.numel)
  return arr.astype(storage.dtype, copy=False)


def _materialise(obj, source: str):
  """`obj` with every `_TensorRef` replaced by its numpy array (a copy of the strided view)."""
  if isinstance(obj, _TensorRef):
    flat = obj.storage.array
    if flat is None:
      raise CheckpointError(f"{source}: storage {obj.storage.key} has no data record")
    if any(s == 0 for s in obj.size):
      return np.zeros(obj.size, flat.dtype)
    if len(obj.size) != len(obj.stride) or any(s < 0 for s in obj.stride):
      raise CheckpointError(f"{source}: tensor of size {obj.size} has stride {obj.stride}")
    last = obj.offset + sum((n - 1) * s for n, s in zip(obj.size, obj.stride, strict=True))
    if obj.offset < 0 or last >= flat.size:
      raise CheckpointError(
        f"{source}: tensor of size {obj.size}, stride {obj.stride} at offset {obj.offset} "
        f"reaches element {last} of storage {obj.storage.key}, which has {flat.size}"
      )
    view = np.lib.stride_tricks.as_strided(
      flat[obj.offset :],
      shape=obj.size,
      strides=tuple(s * flat.itemsize for s in obj.stride),
      writeable=False,
    )
    return np.array(view)
  if isinstance(obj, dict):
    out = type(obj)() if isinstance(obj, collections.OrderedDict) else {}
    for k, v in obj.items():
      out[k] = _materialise(v, source)
    return out
  if isinstance(obj, list):
    return [_materialise(v, source) for v in obj]
  if isinstance(obj, tuple):
    return tuple(_materialise(v, source) for v in obj)
  if isinstance(obj, (_Storage, _StorageType)):
    raise CheckpointError(f"{source}: holds a bare storage; save tensors, not storages")
  return obj


def _read_zip(path: pathlib.Path) -> Any:
  with zipfile.ZipFile(path) as zf:
    names = zf.namelist()
    pkls = [n for n in names if n.endswith("data.pkl") and n.count("/") <= 1]
    if len(pkls) != 1:
      raise CheckpointError(
        f"{path}: a zip file but not a torch.save checkpoint (found {len(pkls)} data.pkl "
        "records, 1 expected)"
      )
    root = pkls[0][: -len("data.pkl")]
    little = True
    if root + "byteorder" in names:
      little = zf.read(root + "byteorder").decode().strip() != "big"
    storages: dict[str, _Storage] = {}
    with zf.open(pkls[0]) as f:
      obj = _RestrictedUnpickler(f, str(path), storages).load()
    for key, storage in storages.items():
      record = f"{root}data/{key}"
      if record not in names:
        raise CheckpointError(f"{path}: storage {key} has no record {record}")
      storage.array = _flat_array(zf.read(record), storage, little, str(path))
  return _materialise(obj, str(path))


def _read_legacy(path: pathlib.Path) -> Any:
  storages: dict[str, _Storage] = {}
  with open(path, "rb") as f:
    try:
      magic = _RestrictedUnpickler(f, str(path), storages).load()
    except (pickle.UnpicklingError, EOFError, ValueError) as e:
      if isinstance(e, CheckpointError):
        raise
      raise CheckpointError(
        f"{path}: neither a torch.save zip nor a legacy torch file ({e})"
      ) from e
    if magic != _LEGACY_MAGIC:
      raise CheckpointError(
        f"{path}: not a torch.save file (no zip archive, no legacy magic number); a plain "
        "pickle or a safetensors file is not read here"
      )
    protocol = _RestrictedUnpickler(f, str(path), storages).load()
    if protocol != _LEGACY_PROTOCOL:
      raise CheckpointError(f"{path}: legacy torch protocol {protocol}, {_LEGACY_PROTOCOL} known")
    sys_info = _RestrictedUnpickler(f, str(path), storages).load()
    little = bool(sys_info.get("little_endian", True)) if isinstance(sys_info, dict) else True
    obj = _RestrictedUnpickler(f, str(path), storages).load()
    keys = _RestrictedUnpickler(f, str(path), storages).load()
    for key in keys:
      storage = storages.get(str(key))
      if storage is None:
        raise CheckpointError(f"{path}: data of storage {key}, which no tensor uses")
      numel = int.from_bytes(f.read(8), "little" if little else "big")
      raw = f.read(numel * storage.dtype.itemsize)
      storage.numel = numel
      storage.array = _flat_array(raw, storage, little, str(path))
  return _materialise(obj, str(path))


def read_torch_checkpoint(path: str | os.PathLike) -> Any:
  """The object a `torch.save` file holds, tensors as numpy arrays, without torch or code.

  Args:
    path: a file written by `torch.save` (zip format, or the legacy format of torch < 1.6).

  Returns:
    The saved object: dicts (OrderedDicts stay OrderedDicts), lists, tuples, numbers, strings
    and numpy arrays (tensors, with their dtype; bfloat16 as ml_dtypes.bfloat16; parameters as
    their data).

  Raises:
    CheckpointError: the file names a global outside `ALLOWED_GLOBALS` (it would run code), is
      not a torch file, or is truncated or inconsistent.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise CheckpointError(f"{path}: no such checkpoint file")
  if zipfile.is_zipfile(path):
    return _read_zip(path)
  return _read_legacy(path)


def state_dict_arrays(obj: Any, source: str = "checkpoint") -> dict[str, np.ndarray]:
  """The state dict of a checkpoint object: its name -> array entries.

  Args:
    obj: what `read_torch_checkpoint` returned: a state dict, or a training checkpoint holding
      one under "model", "state_dict" or "model_state_dict" (detectron2, Lightning, ...).
    source: the file, for error messages.

  Returns:
    Tensor name -> numpy array (entries that are not arrays are dropped).
  """
  if isinstance(obj, dict):
    for key in ("model", "state_dict", "model_state_dict"):
      if isinstance(obj.get(key), dict):
        return state_dict_arrays(obj[key], source)
    arrays = {str(k): v for k, v in obj.items() if isinstance(v, np.ndarray)}
    if arrays:
      return arrays
  raise CheckpointError(
    f"{source}: no state dict found (a dict of tensors, or one under 'model' / 'state_dict'); "
    f"the file holds a {type(obj).__name__}"
    + (f" with keys {sorted(map(str, obj))[:8]}" if isinstance(obj, dict) else "")
  )


# ----------------------------------------------------------------------------- name mapping


@dataclasses.dataclass(frozen=True)
class _ConvNorm:
  """Our ConvNormAct at `ours` <- a bias-free conv weight and a batch norm (name prefix)."""

  ours: str
  conv: str
  norm: str
  rgb_from_bgr: bool = False


@dataclasses.dataclass(frozen=True)
class _ConvBias:
  """Our Conv with bias at `ours` <- weight and bias; `identity_if_missing` for timm's eSE."""

  ours: str
  weight: str
  bias: str
  identity_if_missing: bool = False


_ANCHORS = {
  ("VoVNet", "dd3d"): "stem.stem_1/conv.weight",
  ("VoVNet", "timm"): "stem.0.conv.weight",
  ("ResNet", "timm"): "layer1.0.conv1.weight",
}


def _vovnet_units(net: VoVNet, fmt: str, p: str, bgr: bool) -> Iterator[_ConvNorm | _ConvBias]:
  for k in range(len(net.stem)):
    first = bgr and k == 0
    if fmt == "dd3d":
      src = f"{p}stem.stem_{k + 1}"
      yield _ConvNorm(f"stem.{k}", f"{src}/conv.weight", f"{src}/norm", first)
    else:
      yield _ConvNorm(f"stem.{k}", f"{p}stem.{k}.conv.weight", f"{p}stem.{k}.bn", first)
  for i, stage in enumerate(net.stages):
    for j, block in enumerate(stage):
      ours = f"stages.{i}.{j}"
      if fmt == "dd3d":
        name = f"OSA{i + 2}_{j + 1}"
        src = f"{p}stage{i + 2}.{name}"
        for n in range(len(block.layers)):
          conv = f"{src}.layers.{n}.{name}_{n}"
          yield _ConvNorm(f"{ours}.layers.{n}", f"{conv}/conv.weight", f"{conv}/norm")
        conv = f"{src}.concat.{name}_concat"
        yield _ConvNorm(f"{ours}.concat", f"{conv}/conv.weight", f"{conv}/norm")
        yield _ConvBias(f"{ours}.ese.fc", f"{src}.ese.fc.weight", f"{src}.ese.fc.bias")
      else:
        src = f"{p}stages.{i}.blocks.{j}"
        for n in range(len(block.layers)):
          conv = f"{src}.conv_mid.{n}"
          yield _ConvNorm(f"{ours}.layers.{n}", f"{conv}.conv.weight", f"{conv}.bn")
        conv = f"{src}.conv_concat"
        yield _ConvNorm(f"{ours}.concat", f"{conv}.conv.weight", f"{conv}.bn")
        fc = f"{src}.attn.fc"
        yield _ConvBias(f"{ours}.ese.fc", f"{fc}.weight", f"{fc}.bias", identity_if_missing=True)


def _resnet_units(net: ResNet, p: str, bgr: bool) -> Iterator[_ConvNorm]:
  yield _ConvNorm("stem", f"{p}conv1.weight", f"{p}bn1", bgr)
  for i, layer in enumerate(net.layers):
    for j, block in enumerate(layer):
      src = f"{p}layer{i + 1}.{j}"
      ours = f"layers.{i}.{j}"
      yield _ConvNorm(f"{ours}.conv1", f"{src}.conv1.weight", f"{src}.bn1")
      yield _ConvNorm(f"{ours}.conv2", f"{src}.conv2.weight", f"{src}.bn2")
      if block.downsample is not None:
        yield _ConvNorm(f"{ours}.downsample", f"{src}.downsample.0.weight", f"{src}.downsample.1")


def source_names(backbone: nnx.Module, fmt: str, prefix: str = "") -> list[str]:
  """The checkpoint tensor names `load_backbone_weights` reads for `backbone` in format `fmt`.

  Args:
    backbone: our VoVNet or ResNet.
    fmt: "timm" or "dd3d".
    prefix: the trunk's prefix in the file (e.g. "backbone.bottom_up.").

  Returns:
    Names of conv weights, batch-norm weight/bias/running_mean/running_var and eSE fc
    weight/bias, in the order of our layers.
  """
  names = []
  for unit in _units(backbone, fmt, prefix, bgr=False):
    if isinstance(unit, _ConvNorm):
      names.append(unit.conv)
      names += [f"{unit.norm}.{s}" for s in ("weight", "bias", "running_mean", "running_var")]
    else:
      names += [unit.weight, unit.bias]
  return names


def _units(backbone: nnx.Module, fmt: str, prefix: str, bgr: bool):
  if isinstance(backbone, VoVNet):
    return list(_vovnet_units(backbone, fmt, prefix, bgr))
  if isinstance(backbone, ResNet):
    if fmt != "timm":
      raise CheckpointError(f"a ResNet loads timm/torchvision names (format 'timm'), not {fmt!r}")
    return list(_resnet_units(backbone, prefix, bgr))
  raise CheckpointError(
    f"pretrained weights load into VoVNet (vovnet99) or ResNet (resnet34), not "
    f"{type(backbone).__name__}: set model.backbone to the checkpoint's architecture"
  )


def _resolve_format(backbone: nnx.Module, names: list[str], fmt: str, source: str) -> str:
  if fmt not in FORMATS:
    raise CheckpointError(f"unknown checkpoint format {fmt!r}; choose one of {FORMATS}")
  kind = type(backbone).__name__
  if fmt != "auto":
    return fmt
  if kind == "VoVNet" and any(n.endswith(_ANCHORS[("VoVNet", "dd3d")]) for n in names):
    return "dd3d"
  return "timm"


def _find_prefix(names: list[str], anchor: str, source: str, what: str) -> str:
  found = sorted(
    n[: -len(anchor)]
    for n in names
    if n.endswith(anchor) and (len(n) == len(anchor) or n[-len(anchor) - 1] == ".")
  )
  if len(found) == 1:
    return found[0]
  if not found:
    raise CheckpointError(
      f"{source}: no tensor named like {anchor!r}, so no {what} trunk in this file (its first "
      f"names: {names[:4]}); pass the format the file is in (model.backbone_weights_format: "
      "'timm' for timm/torchvision, 'dd3d' for DD3D/vovnet-detectron2) and the architecture it "
      "was trained as (model.backbone)"
    )
  raise CheckpointError(
    f"{source}: several {what} trunks, under the prefixes {found}; choose one with prefix="
  )


# ----------------------------------------------------------------------------- loading


@dataclasses.dataclass(frozen=True)
class BackboneLoadReport:
  """What `load_backbone_weights` did; paths are our dotted parameter paths with their shapes.

  Attributes:
    source: the checkpoint file.
    fmt: the format its names were read in ("timm" or "dd3d").
    prefix: where the trunk sits in the file ("" or e.g. "backbone.bottom_up.").
    loaded: our parameters set from the file.
    identity: our eSE parameters set to the identity (timm's blocks without attention).
    missing: our parameters the file has no tensors for (they keep their initialisation).
    unused: the file's tensors (names, shapes) that went into no parameter.
  """

  source: str
  fmt: str
  prefix: str
  loaded: dict[str, tuple[int, ...]]
  identity: dict[str, tuple[int, ...]]
  missing: dict[str, tuple[int, ...]]
  unused: dict[str, tuple[int, ...]]

  KINDS = ("loaded", "identity", "missing", "unused")

  def to_dict(self) -> dict[str, Any]:
    """JSON-ready: source, format, prefix and every path of each kind with its shape."""
    return {
      "source": self.source,
      "format": self.fmt,
      "prefix": self.prefix,
      **{k: {p: list(s) for p, s in getattr(self, k).items()} for k in self.KINDS},
    }

  def table(self, depth: int = 2) -> str:
    """Markdown table of parameter counts per module (module paths cut to `depth` parts).

    Our modules for loaded / identity / missing; the file's for unused (after its prefix).
    """
    rows: dict[str, dict[str, int]] = {}
    for kind in self.KINDS:
      for path, shape in getattr(self, kind).items():
        parts = path.removeprefix(self.prefix).split(".") if kind == "unused" else path.split(".")
        module = ".".join(parts[:-1][:depth] or parts)
        module = f"(file) {module}" if kind == "unused" else module
        row = rows.setdefault(module, dict.fromkeys(self.KINDS, 0))
        row[kind] += int(np.prod(shape, dtype=np.int64))
    lines = [
      f"backbone weights from {self.source} (format {self.fmt}, prefix {self.prefix!r})",
      "",
      "| module | loaded | identity | missing | unused |",
      "|---|---|---|---|---|",
    ]
    for module, counts in sorted(rows.items()):
      cells = " | ".join(f"{counts[k]:,}" if counts[k] else "-" for k in self.KINDS)
      lines.append(f"| {module} | {cells} |")
    total = " | ".join(f"{sum(r[k] for r in rows.values()):,}" for k in self.KINDS)
    lines.append(f"| total | {total} |")
    return "\n".join(lines)


def _module_at(root: nnx.Module, path: str):
  obj = root
  for part in path.split("."):
    obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
  return obj


def _shape_error(source, name, got, ours, want, fix_shape, kind) -> CheckpointError:
  return CheckpointError(
    f"{source}: tensor {name} has shape {tuple(got)}, but our {ours} needs {tuple(want)} "
    f"({fix_shape}): the file holds another {kind} than this backbone. Build the backbone the "
    "checkpoint was trained as (model.backbone, and VoVNet/ResNet widths), or load a checkpoint "
    "of this architecture"
  )


def load_backbone_weights(
  backbone: nnx.Module,
  path: str | os.PathLike,
  fmt: str = "auto",
  *,
  bgr: bool | None = None,
  prefix: str | None = None,
  strict: bool = True,
  eps: float = 1e-5,
) -> BackboneLoadReport:
  """Sets `backbone`'s parameters (in place) from a PyTorch checkpoint of the same trunk.

  Works on initialised and on abstract (`nnx.eval_shape`) backbones alike.

  Args:
    backbone: our `VoVNet` or `ResNet` with `norm="frozen_bn"`.
    path: a `torch.save` file: a state dict or a checkpoint holding one under "model" /
      "state_dict" (DD3D's `dd3d_det_final.pth`, timm's `pytorch_model.bin`, a torchvision file).
    fmt: "auto", "timm" or "dd3d" (module docstring).
    bgr: the checkpoint was trained on BGR input (reverses the first conv's input channels);
      None: True for "dd3d", False for "timm".
    prefix: the trunk's name prefix in the file; None: found from the names.
    strict: raise when any of our parameters has no tensor in the file.
    eps: the batch norms' epsilon.

  Returns:
    The report of loaded, identity-filled, missing and unused arrays.

  Raises:
    CheckpointError: unsafe or unreadable file, another format or architecture, a shape that
      does not fit, a group-norm backbone, or (strict) missing tensors.
  """
  source = str(path)
  arrays = state_dict_arrays(read_torch_checkpoint(path), source)
  names = list(arrays)
  fmt = _resolve_format(backbone, names, fmt, source)
  kind = type(backbone).__name__
  if (kind, fmt) not in _ANCHORS:
    _units(backbone, fmt, "", False)  # raises the error naming what fits
  if prefix is None:
    prefix = _find_prefix(names, _ANCHORS[(kind, fmt)], source, f"{kind} ({fmt} names)")
  bgr = (fmt == "dd3d") if bgr is None else bool(bgr)

  state = nnx.state(backbone, nnx.Param)
  flat = {
    ".".join(map(str, k)): v
    for k, v in traverse_util.flatten_dict(
      nnx.to_pure_dict(state) if hasattr(nnx, "to_pure_dict") else state.to_pure_dict()
    ).items()
  }
  new: dict[str, np.ndarray] = {}
  identity: dict[str, tuple[int, ...]] = {}
  missing: dict[str, tuple[int, ...]] = {}
  used: set[str] = set()

  def take(name: str) -> np.ndarray | None:
    if name not in arrays:
      return None
    used.add(name)
    return np.asarray(arrays[name])

  def conv_kernel(name: str, ours: str, rgb_from_bgr: bool) -> np.ndarray | None:
    want = tuple(flat[ours].shape)  # HWIO
    w = take(name)
    if w is None:
      return None
    torch_shape = (want[3], want[2], want[0], want[1])
    if w.shape != torch_shape:
      raise _shape_error(
        source, name, w.shape, ours, torch_shape, f"PyTorch OIHW of our HWIO {want}", "layer"
      )
    k = w.astype(np.float32).transpose(2, 3, 1, 0)
    return k[:, :, ::-1, :].copy() if rgb_from_bgr else k

  for unit in _units(backbone, fmt, prefix, bgr):
    if isinstance(unit, _ConvNorm):
      norm = _module_at(backbone, unit.ours).norm
      if not isinstance(norm, FrozenBatchNorm):
        raise CheckpointError(
          f"{source}: our {unit.ours}.norm is {type(norm).__name__}; batch-norm checkpoints "
          "fold only into norm='frozen_bn' (set model.backbone_norm='frozen_bn')"
        )
      kernel = f"{unit.ours}.conv.kernel"
      k = conv_kernel(unit.conv, kernel, unit.rgb_from_bgr)
      if k is None:
        missing[kernel] = tuple(flat[kernel].shape)
      else:
        new[kernel] = k
      stats = [take(f"{unit.norm}.{s}") for s in ("weight", "bias", "running_mean", "running_var")]
      take(f"{unit.norm}.num_batches_tracked")
      channels = tuple(flat[f"{unit.ours}.norm.scale"].shape)
      if any(s is None for s in stats):
        for leaf in ("scale", "bias"):
          missing[f"{unit.ours}.norm.{leaf}"] = channels
        continue
      for s, leaf in zip(stats, ("weight", "bias", "running_mean", "running_var"), strict=True):
        if s.shape != channels:
          raise _shape_error(
            source, f"{unit.norm}.{leaf}", s.shape, f"{unit.ours}.norm", channels, "C", "layer"
          )
      scale, bias = FrozenBatchNorm.fold(*stats, eps=eps)
      new[f"{unit.ours}.norm.scale"], new[f"{unit.ours}.norm.bias"] = scale, bias
    else:
      kernel, bias_path = f"{unit.ours}.kernel", f"{unit.ours}.bias"
      k = conv_kernel(unit.weight, kernel, False)
      b = take(unit.bias)
      if k is None and b is None and unit.identity_if_missing:
        # eSE gate = relu6(0 * mean + 3 + 3) / 6 = 1: the block without attention, exactly.
        new[kernel] = np.zeros(flat[kernel].shape, np.float32)
        new[bias_path] = np.full(flat[bias_path].shape, 3.0, np.float32)
        identity[kernel], identity[bias_path] = (
          tuple(new[kernel].shape),
          tuple(flat[bias_path].shape),
        )
        continue
      if k is None:
        missing[kernel] = tuple(flat[kernel].shape)
      else:
        new[kernel] = k
      if b is None:
        missing[bias_path] = tuple(flat[bias_path].shape)
      elif b.shape != tuple(flat[bias_path].shape):
        raise _shape_error(
          source, unit.bias, b.shape, bias_path, flat[bias_path].shape, "C", "layer"
        )
      else:
        new[bias_path] = b.astype(np.float32)

  uncovered = sorted(set(flat) - set(new) - set(missing))
  if uncovered:
    raise CheckpointError(f"{source}: no mapping for our parameters {uncovered[:4]} (a bug)")
  if strict and missing:
    raise CheckpointError(
      f"{source}: {len(missing)} of our {kind} parameters have no tensor in the file "
      f"({fmt} names under prefix {prefix!r}), e.g. {sorted(missing)[:3]}: the file is a "
      "smaller or other trunk; use its architecture, or strict=False to keep the initialisation "
      "of those"
    )

  pure = nnx.to_pure_dict(state) if hasattr(nnx, "to_pure_dict") else state.to_pure_dict()
  updates = traverse_util.flatten_dict(pure)
  for key in updates:
    dotted = ".".join(map(str, key))
    if dotted in new:
      updates[key] = jnp.asarray(new[dotted])
  nnx.replace_by_pure_dict(state, traverse_util.unflatten_dict(updates))
  nnx.update(backbone, state)

  return BackboneLoadReport(
    source=source,
    fmt=fmt,
    prefix=prefix,
    loaded={p: tuple(a.shape) for p, a in new.items() if p not in identity},
    identity=identity,
    missing=missing,
    unused={n: tuple(np.shape(a)) for n, a in arrays.items() if n not in used},
  )
