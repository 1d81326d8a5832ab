"""Pretrained backbones: the torch-free checkpoint reader and the timm / DD3D converters.

The reader's tests write torch.save-format files by hand (zip and legacy layouts, with the same
pickle opcodes torch emits) and need no torch. The equivalence tests build timm's `resnet34` and
`ese_vovnet99b` with random weights and random batch-norm statistics, save them with torch.save,
load them with our reader into our Flax backbones and compare the feature maps on the same images
(relative to the output's scale). DD3D's V2-99 names are checked on the same VoVNet with eSE in
every block (as DD3D builds it), its state dict renamed into vovnet-detectron2's naming and fed BGR
input as DD3D is. They skip when torch or timm is not installed (the `torch` extra).
"""

import collections
import copy
import io
import os
import pickle
import re
import struct
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.models import backbones, pretrained
from drivefuture_jax.runs import build
from drivefuture_jax.runs.configs import load_config

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])
IMAGENET_STD = np.array([0.229, 0.224, 0.225])
# Stage inputs stay even for sizes divisible by 32, where PyTorch's ceil-mode pool equals ours.
IMAGE_HW = (64, 96)


# ----------------------------------------------------------------------------- torch-format writer


class _Global:
  """Pickled as the GLOBAL opcode `module.name`, as torch's own classes and functions are."""

  def __init__(self, module: str, name: str):
    self.module, self.name = module, name

  def __call__(self, *args):  # pickle requires the reduce callable to be callable
    raise AssertionError("never called")


class _Storage:
  def __init__(self, key: str, type_name: str, data: np.ndarray):
    self.key, self.type_name, self.data = key, type_name, np.ascontiguousarray(data).ravel()


class _Tensor:
  """A strided view of a storage, pickled the way torch pickles a tensor."""

  def __init__(self, storage: _Storage, offset: int, size, stride):
    self.storage, self.offset, self.size, self.stride = storage, offset, size, stride

  def __reduce_ex__(self, protocol):
    rebuild = _Global("torch._utils", "_rebuild_tensor_v2")
    args = (self.storage, self.offset, tuple(self.size), tuple(self.stride), False)
    return rebuild, (*args, collections.OrderedDict())


class _TorchPickler(pickle._Pickler):
  """Pure-Python pickler (protocol 2 as torch.save) writing `_Global`s and storage ids."""

  dispatch = dict(pickle._Pickler.dispatch)

  def _save_global(self, obj):
    self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())

  dispatch[_Global] = _save_global

  def __init__(self, file, legacy=False):
    super().__init__(file, protocol=2)
    self.legacy = legacy

  def persistent_id(self, obj):
    if isinstance(obj, _Storage):
      pid = ("storage", _Global("torch", obj.type_name), obj.key, "cpu", obj.data.size)
      return (*pid, None) if self.legacy else pid
    return None


def _dumps(obj, legacy=False) -> bytes:
  buf = io.BytesIO()
  _TorchPickler(buf, legacy).dump(obj)
  return buf.getvalue()


def _storages(obj, found=None) -> dict:
  found = {} if found is None else found
  if isinstance(obj, _Tensor):
    found[obj.storage.key] = obj.storage
  elif isinstance(obj, dict):
    for v in obj.values():
      _storages(v, found)
  elif isinstance(obj, (list, tuple)):
    for v in obj:
      _storages(v, found)
  return found


def _write_zip(path, obj, *, data_pkl: bytes | None = None):
  """A torch.save zip file: archive/data.pkl, archive/byteorder, archive/data/<key>, version."""
  with zipfile.ZipFile(path, "w") as zf:
    zf.writestr("archive/data.pkl", _dumps(obj) if data_pkl is None else data_pkl)
    zf.writestr("archive/byteorder", "little")
    for key, s in _storages(obj).items():
      zf.writestr(f"archive/data/{key}", s.data.astype(s.data.dtype.newbyteorder("<")).tobytes())
    zf.writestr("archive/version", "3\n")


def _write_legacy(path, obj):
  """torch < 1.6's file: magic, protocol, sys_info, the object, storage keys, raw storages."""
  storages = _storages(obj)
  with open(path, "wb") as f:
    f.write(_dumps(0x1950A86A20F9469CFC6C))
    f.write(_dumps(1001))
    f.write(_dumps({"protocol_version": 1001, "little_endian": True, "type_sizes": {}}))
    f.write(_dumps(obj, legacy=True))
    f.write(_dumps(list(storages)))
    for s in storages.values():
      f.write(struct.pack("<q", s.data.size) + s.data.astype("<" + s.data.dtype.str[1:]).tobytes())


def _tensor(key: str, array: np.ndarray, type_name: str = "FloatStorage") -> _Tensor:
  a = np.array(array, order="C")  # ascontiguousarray would make a 0-d array 1-d
  stride = tuple(s // a.itemsize for s in a.strides)
  return _Tensor(_Storage(key, type_name, a), 0, a.shape, stride)


def _sample_checkpoint():
  """A detectron2-like checkpoint and the arrays its tensors must read back as."""
  rng = np.random.default_rng(0)
  base = rng.standard_normal(24).astype(np.float32)
  shared = _Storage("0", "FloatStorage", base)
  expected = {
    "w": base[:12].reshape(3, 4),
    "w_t": base[2:14].reshape(3, 4).T,  # offset 2, transposed strides, same storage
    "half": rng.standard_normal((2, 3)).astype(np.float16),
    "count": np.array(7, np.int64),
    "mask": np.array([True, False, True]),
    "empty": np.zeros((0, 3), np.float32),
  }
  model = collections.OrderedDict(
    w=_Tensor(shared, 0, (3, 4), (4, 1)),
    w_t=_Tensor(shared, 2, (4, 3), (1, 4)),
    half=_tensor("1", expected["half"], "HalfStorage"),
    count=_tensor("2", expected["count"], "LongStorage"),
    mask=_tensor("3", expected["mask"], "BoolStorage"),
    empty=_Tensor(_Storage("4", "FloatStorage", np.zeros(0, np.float32)), 0, (0, 3), (3, 1)),
  )
  obj = {"model": model, "iteration": 7, "__author__": "test", "nested": [1.5, ("a", b"\x00")]}
  return obj, expected


def _check_sample(loaded, expected):
  assert loaded["iteration"] == 7 and loaded["__author__"] == "test"
  assert loaded["nested"] == [1.5, ("a", b"\x00")]
  assert isinstance(loaded["model"], collections.OrderedDict)
  assert list(loaded["model"]) == list(expected)
  for name, want in expected.items():
    got = loaded["model"][name]
    assert got.dtype == want.dtype and got.shape == want.shape, name
    np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- reader


def test_reads_hand_written_zip_checkpoint(tmp_path):
  obj, expected = _sample_checkpoint()
  _write_zip(tmp_path / "ckpt.pth", obj)
  _check_sample(pretrained.read_torch_checkpoint(tmp_path / "ckpt.pth"), expected)


def test_reads_hand_written_legacy_checkpoint(tmp_path):
  obj, expected = _sample_checkpoint()
  _write_legacy(tmp_path / "legacy.pth", obj)
  _check_sample(pretrained.read_torch_checkpoint(tmp_path / "legacy.pth"), expected)


class _RunsCode:
  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("layout", ["zip", "plain pickle"])
def test_refuses_a_pickle_that_runs_code(tmp_path, layout):
  marker = tmp_path / "pwned"
  payload = pickle.dumps({"model": _RunsCode(marker)}, protocol=2)
  path = tmp_path / "evil.pth"
  if layout == "zip":
    _write_zip(path, {}, data_pkl=payload)
  else:
    path.write_bytes(payload)
  with pytest.raises(pretrained.CheckpointError) as err:
    pretrained.read_torch_checkpoint(path)
  assert str(path) in str(err.value)
  assert re.search(r"(posix|os|nt)\.system", str(err.value))
  assert "state dict" in str(err.value)
  assert not marker.exists()


def test_refuses_a_pickled_module_and_names_the_fix(tmp_path):
  payload = _dumps(_Global("torch.nn.modules.conv", "Conv2d"))
  _write_zip(tmp_path / "model.pth", {}, data_pkl=payload)
  with pytest.raises(pretrained.CheckpointError, match=r"torch\.nn\.modules\.conv\.Conv2d"):
    pretrained.read_torch_checkpoint(tmp_path / "model.pth")


def test_truncated_storage_and_other_files_are_errors(tmp_path):
  tensor = _tensor("0", np.arange(6, dtype=np.float32))
  with zipfile.ZipFile(tmp_path / "short.pth", "w") as zf:
    zf.writestr("archive/data.pkl", _dumps({"x": tensor}))
    zf.writestr("archive/data/0", b"\x00" * 8)
  with pytest.raises(pretrained.CheckpointError, match="short.pth.*truncated"):
    pretrained.read_torch_checkpoint(tmp_path / "short.pth")
  (tmp_path / "notes.txt").write_text("not a checkpoint")
  with pytest.raises(pretrained.CheckpointError, match="notes.txt"):
    pretrained.read_torch_checkpoint(tmp_path / "notes.txt")
  with pytest.raises(pretrained.CheckpointError, match="no such checkpoint"):
    pretrained.read_torch_checkpoint(tmp_path / "missing.pth")


# ----------------------------------------------------------------------------- DD3D names

# Names as vovnet-detectron2's VoVNet (DD3D's tridet/modeling/feature_extractor/vovnet.py) builds
# them for V-99-eSE: conv3x3/conv1x1 add "{module}_{postfix}/conv" and ".../norm" to an
# nn.Sequential; _OSA_module holds `layers` (a ModuleList), `concat` and `ese` (eSEModule.fc).
DD3D_SAMPLE_NAMES = (
  "stem.stem_1/conv.weight",
  "stem.stem_3/norm.running_var",
  "stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight",
  "stage2.OSA2_1.concat.OSA2_1_concat/norm.bias",
  "stage2.OSA2_1.ese.fc.weight",
  "stage3.OSA3_3.layers.4.OSA3_3_4/norm.running_mean",
  "stage4.OSA4_9.concat.OSA4_9_concat/conv.weight",
  "stage5.OSA5_3.ese.fc.bias",
)


def _dd3d_spec_names(stem, stage_ch, out_ch, blocks, layers, in_ch=3):
  """DD3D names -> PyTorch shapes from VoVNet's hyperparameters (written from the reference
  naming, independently of the converter)."""
  shapes = {}

  def conv_norm(name, c_in, c_out, k):
    shapes[f"{name}/conv.weight"] = (c_out, c_in, k, k)
    for leaf in ("weight", "bias", "running_mean", "running_var"):
      shapes[f"{name}/norm.{leaf}"] = (c_out,)

  chans = [in_ch, *stem]
  for i in range(3):
    conv_norm(f"stem.stem_{i + 1}", chans[i], chans[i + 1], 3)
  c_in = stem[-1]
  for s in range(4):
    for b in range(blocks[s]):
      mod = f"OSA{s + 2}_{b + 1}"
      prefix = f"stage{s + 2}.{mod}"
      block_in = c_in if b == 0 else out_ch[s]
      c = block_in
      for n in range(layers):
        conv_norm(f"{prefix}.layers.{n}.{mod}_{n}", c, stage_ch[s], 3)
        c = stage_ch[s]
      conv_norm(f"{prefix}.concat.{mod}_concat", block_in + layers * stage_ch[s], out_ch[s], 1)
      shapes[f"{prefix}.ese.fc.weight"] = (out_ch[s], out_ch[s], 1, 1)
      shapes[f"{prefix}.ese.fc.bias"] = (out_ch[s],)
    c_in = out_ch[s]
  return shapes


SMALL_VOVNET = dict(
  stem_channels=(8, 8, 16),
  stage_channels=(8, 8, 8, 8),
  out_channels=(16, 16, 24, 24),
  blocks_per_stage=(1, 2, 1, 2),
  layers_per_block=2,
)


def _small_vovnet(norm="frozen_bn"):
  return nnx.eval_shape(lambda: backbones.VoVNet(norm=norm, rngs=nnx.Rngs(0), **SMALL_VOVNET))


def _small_dd3d_checkpoint(tmp_path, rng, *, drop=(), reshape=None, name="dd3d.pth"):
  s = SMALL_VOVNET
  shapes = _dd3d_spec_names(
    s["stem_channels"],
    s["stage_channels"],
    s["out_channels"],
    s["blocks_per_stage"],
    s["layers_per_block"],
  )
  arrays = {}
  for n, shape in shapes.items():
    if n in drop:
      continue
    shape = reshape.get(n, shape) if reshape else shape
    if n.endswith("running_var"):
      arrays[n] = rng.uniform(0.5, 2.0, shape).astype(np.float32)
    else:
      arrays[n] = rng.standard_normal(shape).astype(np.float32)
  state = collections.OrderedDict(
    (f"backbone.bottom_up.{n}", _tensor(str(i), a)) for i, (n, a) in enumerate(arrays.items())
  )
  state["backbone.fpn_lateral2.weight"] = _tensor("fpn", np.ones((4, 16, 1, 1), np.float32))
  _write_zip(tmp_path / name, {"model": state, "iteration": 1})
  return tmp_path / name, arrays


def test_dd3d_spec_names_contain_the_reference_names():
  names = _dd3d_spec_names(
    (64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), (1, 3, 9, 3), 5
  )
  assert set(DD3D_SAMPLE_NAMES) <= set(names)
  net = nnx.eval_shape(lambda: backbones.VoVNet(rngs=nnx.Rngs(0)))
  assert set(pretrained.source_names(net, "dd3d")) == set(names)


def test_dd3d_names_load_without_torch(tmp_path):
  rng = np.random.default_rng(1)
  path, arrays = _small_dd3d_checkpoint(tmp_path, rng)
  net = _small_vovnet()
  report = pretrained.load_backbone_weights(net, path)
  assert (report.fmt, report.prefix) == ("dd3d", "backbone.bottom_up.")
  assert not report.missing and not report.identity
  assert set(report.unused) == {"backbone.fpn_lateral2.weight"}
  n_params = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(nnx.state(net, nnx.Param)))
  assert sum(int(np.prod(s)) for s in report.loaded.values()) == n_params
  # The stem kernel: OIHW -> HWIO with the input channels reversed (DD3D takes BGR).
  w = arrays["stem.stem_1/conv.weight"]
  np.testing.assert_array_equal(net.stem[0].conv.kernel[...], w.transpose(2, 3, 1, 0)[:, :, ::-1])
  w = arrays["stage3.OSA3_2.layers.1.OSA3_2_1/conv.weight"]
  np.testing.assert_array_equal(
    net.stages[1][1].layers[1].conv.kernel[...], w.transpose(2, 3, 1, 0)
  )
  bn = {k: arrays[f"stage4.OSA4_1.concat.OSA4_1_concat/norm.{k}"] for k in ("weight", "bias")}
  mean, var = (
    arrays[f"stage4.OSA4_1.concat.OSA4_1_concat/norm.{k}"] for k in ("running_mean", "running_var")
  )
  scale = bn["weight"] / np.sqrt(var + 1e-5)
  np.testing.assert_allclose(net.stages[2][0].concat.norm.scale[...], scale, rtol=1e-6)
  np.testing.assert_allclose(
    net.stages[2][0].concat.norm.bias[...], bn["bias"] - mean * scale, rtol=1e-5, atol=1e-6
  )
  np.testing.assert_array_equal(
    net.stages[3][1].ese.fc.bias[...], arrays["stage5.OSA5_2.ese.fc.bias"]
  )
  table = report.table()
  assert "| stages.1 |" in table and "(file) backbone.fpn_lateral2" in table
  assert report.to_dict()["unused"] == {"backbone.fpn_lateral2.weight": [4, 16, 1, 1]}


def test_shape_mismatch_names_tensor_shapes_and_fix(tmp_path):
  name = "stage3.OSA3_1.layers.0.OSA3_1_0/conv.weight"
  path, _ = _small_dd3d_checkpoint(
    tmp_path, np.random.default_rng(2), reshape={name: (8, 12, 3, 3)}
  )
  with pytest.raises(pretrained.CheckpointError) as err:
    pretrained.load_backbone_weights(_small_vovnet(), path)
  msg = str(err.value)
  assert f"backbone.bottom_up.{name}" in msg and str(path) in msg
  assert "(8, 12, 3, 3)" in msg and "(8, 16, 3, 3)" in msg and "model.backbone" in msg


def test_missing_tensors_group_norm_and_wrong_architecture_are_errors(tmp_path):
  rng = np.random.default_rng(3)
  drop = {"stage5.OSA5_2.ese.fc.weight", "stage5.OSA5_2.ese.fc.bias"}
  path, _ = _small_dd3d_checkpoint(tmp_path, rng, drop=drop)
  with pytest.raises(pretrained.CheckpointError, match="stages.3.1.ese.fc.*strict=False"):
    pretrained.load_backbone_weights(_small_vovnet(), path)
  net = nnx.eval_shape(lambda: backbones.VoVNet(rngs=nnx.Rngs(0), **SMALL_VOVNET))
  report = pretrained.load_backbone_weights(net, path, strict=False)
  assert set(report.missing) == {"stages.3.1.ese.fc.kernel", "stages.3.1.ese.fc.bias"}
  path, _ = _small_dd3d_checkpoint(tmp_path, rng, name="full.pth")
  with pytest.raises(pretrained.CheckpointError, match="backbone_norm='frozen_bn'"):
    pretrained.load_backbone_weights(_small_vovnet("group_norm"), path)
  resnet = nnx.eval_shape(lambda: backbones.ResNet(rngs=nnx.Rngs(0)))
  with pytest.raises(
    pretrained.CheckpointError, match="layer1.0.conv1.weight.*backbone_weights_format"
  ):
    pretrained.load_backbone_weights(resnet, path)
  with pytest.raises(pretrained.CheckpointError, match="'timm'"):
    pretrained.load_backbone_weights(resnet, path, "dd3d")
  tiny = nnx.eval_shape(lambda: backbones.TinyCNN(rngs=nnx.Rngs(0)))
  with pytest.raises(pretrained.CheckpointError, match="TinyCNN.*model.backbone"):
    pretrained.load_backbone_weights(tiny, path)
  with pytest.raises(pretrained.CheckpointError, match="choose one of"):
    pretrained.load_backbone_weights(_small_vovnet(), path, "caffe")


# ----------------------------------------------------------------------------- against timm


@pytest.fixture(scope="module")
def torch_timm():
  torch = pytest.importorskip("torch", reason="torch is not installed (pip install -e '.[torch]')")
  timm = pytest.importorskip("timm", reason="timm is not installed (pip install -e '.[torch]')")
  torch.set_num_threads(2)
  return torch, timm


def _inputs(torch, bgr=False):
  """(images (N, H, W, 3) in [0, 255] for ours, the same normalised as NCHW torch input)."""
  images = np.random.default_rng(0).uniform(0, 255, (2, *IMAGE_HW, 3)).astype(np.float32)
  x = (images / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
  if bgr:
    x = x[..., ::-1]
  return images, torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).float()


def _randomise_batch_norms(torch, model, seed, x):
  """Random affine and running statistics near those of the data (eval mode afterwards).

  With statistics drawn blindly, a 99-layer trunk of random weights is chaotic: activations
  grow to ~1e5 and eSE gates flip on rounding, so that torch itself disagrees with torch after
  an exact rewrite (the stem kernel flipped for BGR input) by 45 %. Statistics measured on
  the test's input `x` (one train-mode pass, after the affine is set; at 64 x 96 the last stage
  has 2 x 3 positions, too few for the statistics of other images to fit) and then perturbed by
  a few percent keep every layer's output of order 1.
  """
  gen = torch.Generator().manual_seed(seed)
  norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
  with torch.no_grad():
    for m in norms:
      c = m.num_features
      m.weight.copy_(torch.rand(c, generator=gen) * 0.5 + 0.75)  # timm zero-inits some
      m.bias.copy_(torch.randn(c, generator=gen) * 0.1)
      m.reset_running_stats()
      m.momentum = None  # cumulative average: one pass gives the batch statistics
    model.train()
    model.forward_features(x)
    for m in norms:
      c = m.num_features
      m.running_mean.add_(torch.randn(c, generator=gen) * 0.05 * m.running_var.sqrt())
      m.running_var.mul_(torch.rand(c, generator=gen) * 0.2 + 0.9)
  return model.eval()


def _compare(torch, ref_model, ours, images, x, path) -> tuple[float, float, float]:
  """(ours, torch float32, ours in float64) against torch in float64: max |diff| / max |ref|.

  A deep random trunk on 64 x 96 images magnifies float32 rounding (the last stage has 2 x 3
  positions, so its batch norms subtract means much larger than their deviations): VoVNet-99's
  own float32 run is ~1e-4 away from its float64 run. So the mapping itself is checked with
  both sides computing in float64: the same file loaded into a float64 copy of our trunk must
  give torch's float64 output to 1e-4 (only our output's float32 cast and the float32 constants
  of the normalisation round). Our float32 run must then be within 1e-4 of it or as close as
  torch's own float32 output.
  """
  with torch.no_grad():
    ref32 = ref_model.forward_features(x).numpy().transpose(0, 2, 3, 1)
    ref64 = copy.deepcopy(ref_model).double().forward_features(x.double())
  ref64 = ref64.numpy().transpose(0, 2, 3, 1)
  got = np.asarray(ours(jnp.asarray(images)))
  with jax.enable_x64(True):
    wide = nnx.eval_shape(lambda: type(ours)(rngs=nnx.Rngs(0), dtype=jnp.float64))
    pretrained.load_backbone_weights(wide, path)
    graphdef, state = nnx.split(wide)
    wide = nnx.merge(graphdef, jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), state))
    got64 = np.asarray(wide(jnp.asarray(images, jnp.float64)))
  assert got.shape == got64.shape == ref64.shape
  scale = np.abs(ref64).max()
  rel, rel_torch, rel64 = (float(np.abs(a - ref64).max() / scale) for a in (got, ref32, got64))
  print(
    f"max |diff| / max |ref|: ours {rel:.2e}, torch float32 {rel_torch:.2e}, ours in float64 "
    f"{rel64:.2e} (scale {scale:.3g})"
  )
  return rel, rel_torch, rel64


def _close(rel: float, rel_torch: float, rel64: float) -> bool:
  return rel64 < 1e-4 and rel < max(1e-4, 2.0 * rel_torch)


def test_timm_resnet34_matches_pytorch(torch_timm, tmp_path):
  torch, timm = torch_timm
  torch.manual_seed(0)
  images, x = _inputs(torch)
  ref = _randomise_batch_norms(torch, timm.create_model("resnet34", pretrained=False), 0, x)
  torch.save(ref.state_dict(), tmp_path / "resnet34.pth")
  ours = nnx.eval_shape(lambda: backbones.ResNet(rngs=nnx.Rngs(0)))
  report = pretrained.load_backbone_weights(ours, tmp_path / "resnet34.pth")
  assert report.fmt == "timm" and not report.missing and not report.identity
  assert set(report.unused) == {"fc.weight", "fc.bias"}
  assert _close(*_compare(torch, ref, ours, images, x, tmp_path / "resnet34.pth"))


def test_timm_ese_vovnet99b_matches_pytorch(torch_timm, tmp_path):
  torch, timm = torch_timm
  torch.manual_seed(1)
  images, x = _inputs(torch)
  ref = timm.create_model("ese_vovnet99b", pretrained=False)
  ref = _randomise_batch_norms(torch, ref, 1, x)
  # A training checkpoint around the state dict, under a DataParallel prefix.
  state = {f"module.{k}": v for k, v in ref.state_dict().items()}
  torch.save({"state_dict": state, "epoch": 3}, tmp_path / "vovnet.pth")
  ours = nnx.eval_shape(lambda: backbones.VoVNet(rngs=nnx.Rngs(0)))
  report = pretrained.load_backbone_weights(ours, tmp_path / "vovnet.pth", "auto")
  assert (report.fmt, report.prefix) == ("timm", "module.")
  assert not report.missing and set(report.unused) == {
    "module.head.fc.weight",
    "module.head.fc.bias",
  }
  # timm's eSE sits in the last block of each stage only: the other 12 blocks get the identity.
  assert len(report.identity) == 2 * (16 - 4)
  assert _close(*_compare(torch, ref, ours, images, x, tmp_path / "vovnet.pth"))


def _timm_to_dd3d(name: str) -> str | None:
  """timm's ese_vovnet99b name -> vovnet-detectron2's (None: timm's classifier head)."""
  if name.startswith("head."):
    return None
  name = name.replace(".bn.", ".norm.")
  m = re.fullmatch(r"stem\.(\d)\.(conv|norm)\.(\w+)", name)
  if m:
    return f"stem.stem_{int(m[1]) + 1}/{m[2]}.{m[3]}"
  m = re.fullmatch(r"stages\.(\d)\.blocks\.(\d+)\.(.+)", name)
  stage, block, rest = int(m[1]) + 2, int(m[2]) + 1, m[3]
  mod = f"OSA{stage}_{block}"
  if rest.startswith("attn.fc."):
    return f"stage{stage}.{mod}.ese.fc.{rest.removeprefix('attn.fc.')}"
  m = re.fullmatch(r"conv_mid\.(\d)\.(conv|norm)\.(\w+)", rest)
  if m:
    return f"stage{stage}.{mod}.layers.{m[1]}.{mod}_{m[1]}/{m[2]}.{m[3]}"
  m = re.fullmatch(r"conv_concat\.(conv|norm)\.(\w+)", rest)
  return f"stage{stage}.{mod}.concat.{mod}_concat/{m[1]}.{m[2]}"


def test_dd3d_v2_99_matches_pytorch(torch_timm, tmp_path):
  torch, timm = torch_timm
  from timm.layers import EffectiveSEModule

  torch.manual_seed(2)
  ref = timm.create_model("ese_vovnet99b", pretrained=False)
  # DD3D's V2-99 has eSE in every OSA block; timm's only in the last of each stage.
  for stage in ref.stages:
    for block in stage.blocks:
      if block.attn is None:
        block.attn = EffectiveSEModule(block.conv_concat.conv.out_channels)
  # DD3D's reference takes BGR images normalised with the BGR-ordered ImageNet statistics.
  images, x = _inputs(torch, bgr=True)
  ref = _randomise_batch_norms(torch, ref, 2, x)
  state = {}
  for name, value in ref.state_dict().items():
    dd3d = _timm_to_dd3d(name)
    if dd3d is not None:
      state[f"backbone.bottom_up.{dd3d}"] = value
  spec = _dd3d_spec_names(
    (64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), (1, 3, 9, 3), 5
  )
  trunk = {k.removeprefix("backbone.bottom_up.") for k in state if "num_batches" not in k}
  assert trunk == set(spec)
  state["backbone.fpn_output5.weight"] = torch.zeros(256, 256, 3, 3)
  torch.save({"model": state, "iteration": 10}, tmp_path / "dd3d_det_final.pth")
  ours = nnx.eval_shape(lambda: backbones.VoVNet(rngs=nnx.Rngs(0)))
  report = pretrained.load_backbone_weights(ours, tmp_path / "dd3d_det_final.pth")
  assert (report.fmt, report.prefix) == ("dd3d", "backbone.bottom_up.")
  assert not report.missing and not report.identity
  assert set(report.unused) == {"backbone.fpn_output5.weight"}
  assert _close(*_compare(torch, ref, ours, images, x, tmp_path / "dd3d_det_final.pth"))


def test_reader_matches_torch_load(torch_timm, tmp_path):
  torch, _ = torch_timm
  base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
  obj = {
    "view": base[1:, 2:].t(),  # offset and strides of a shared storage
    "base": base,
    "bf16": torch.randn(3, 2).to(torch.bfloat16),
    "param": torch.nn.Parameter(torch.randn(5, dtype=torch.float64)),
    "int": torch.tensor([1, -2], dtype=torch.int32),
  }
  for zip_format in (True, False):
    path = tmp_path / f"t{zip_format}.pth"
    torch.save(obj, path, _use_new_zipfile_serialization=zip_format)
    loaded = pretrained.read_torch_checkpoint(path)
    for k, v in obj.items():
      want = v.detach().float().numpy() if k == "bf16" else v.detach().numpy()
      got = loaded[k].astype(np.float32) if k == "bf16" else loaded[k]
      assert got.shape == want.shape, k
      np.testing.assert_array_equal(got, want)


def test_config_fields_reach_the_model_backbone(torch_timm, tmp_path):
  torch, timm = torch_timm
  torch.save(timm.create_model("resnet34", pretrained=False).state_dict(), tmp_path / "r34.pth")
  overrides = ["model.backbone='resnet34'", f"model.backbone_weights='{tmp_path / 'r34.pth'}'"]
  config = load_config("configs/navtrain.py", overrides)
  assert build.backbone_weights(config) == (str(tmp_path / "r34.pth"), "auto")
  model = nnx.merge(*build.abstract_model(config))
  report = pretrained.load_backbone_weights(model.encoder.backbone, *build.backbone_weights(config))
  assert not report.missing and report.loaded
  config.model.backbone_weights_format = "caffe"
  with pytest.raises(ValueError, match="backbone_weights_format"):
    build.backbone_weights(config)
  config.model.backbone_weights = ""
  assert build.backbone_weights(config) is None
