"""Image backbones: VoVNet-99-eSE (V2-99), ResNet-34 and a tiny CNN for tests and CPU demos.

Dimension letters: N images, H and W image height and width, C channels.

Every backbone maps RGB images `(N, H, W, 3)` with values in [0, 255] (uint8 or float) to a
float32 feature map `(N, ceil(H/s), ceil(W/s), C)` with s = `backbone.stride` (32 for VoVNet and
ResNet) and C = `backbone.out_channels`. ImageNet mean/std normalisation happens inside.

Modules hold `nnx.Param`s only (no batch statistics, no RNG state), so they are used functionally:
`graphdef, params = nnx.split(backbone)`. Normalisation layers are either a per-channel affine
(`norm="frozen_bn"`, into which `FrozenBatchNorm.fold` folds a trained batch norm's statistics, the
usual setting for detection-pretrained trunks) or `nnx.GroupNorm` (`norm="group_norm"`).

Layouts follow the public PyTorch models so that their weights load by transposition: conv
kernels are HWIO (PyTorch OIHW -> `w.transpose(2, 3, 1, 0)`), paddings are PyTorch's symmetric
`k // 2`. A checkpoint trained on BGR input loads by reversing the stem kernel's input-channel axis.

Mixed precision: with `dtype=jnp.bfloat16` the parameters stay float32; convolutions take bfloat16
inputs and kernels and accumulate in float32; normalisation runs in float32 and activations are
stored in bfloat16 between layers; the output feature map is float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

Array = jax.Array

# ImageNet statistics of RGB pixel values in [0, 255].
IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)

NORMS = ("frozen_bn", "group_norm")
BACKBONES = ("vovnet99", "resnet34", "tiny")


# ----------------------------------------------------------------------------- layers


class Conv(nnx.Module):
  """2-D convolution, NHWC, HWIO kernel, PyTorch-style symmetric padding `kernel_size // 2`."""

  def __init__(
    self,
    in_channels: int,
    out_channels: int,
    kernel_size: int,
    *,
    rngs: nnx.Rngs,
    stride: int = 1,
    use_bias: bool = False,
    dtype=jnp.float32,
  ):
    """Builds the layer.

    Args:
      in_channels: input channels C_in.
      out_channels: output channels C_out.
      kernel_size: square kernel size k.
      rngs: parameter initialisation keys.
      stride: spatial stride.
      use_bias: add a per-channel bias (convs followed by a norm have none).
      dtype: compute dtype of inputs and kernel; accumulation is float32.
    """
    # He-normal on fan-in, as the PyTorch reference models initialise their convs.
    init = nnx.initializers.variance_scaling(2.0, "fan_in", "normal")
    shape = (kernel_size, kernel_size, in_channels, out_channels)
    self.kernel = nnx.Param(init(rngs.params(), shape, jnp.float32))
    self.bias = nnx.Param(jnp.zeros((out_channels,), jnp.float32)) if use_bias else None
    self.stride = stride
    self.padding = kernel_size // 2
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    """Convolves.

    Args:
      x: (N, H, W, C_in), any float dtype.

    Returns:
      (N, ceil(H/stride), ceil(W/stride), C_out) float32 (odd kernels).
    """
    p = self.padding
    y = jax.lax.conv_general_dilated(
      x.astype(self.dtype),
      self.kernel[...].astype(self.dtype),
      window_strides=(self.stride, self.stride),
      padding=((p, p), (p, p)),
      dimension_numbers=("NHWC", "HWIO", "NHWC"),
      preferred_element_type=jnp.promote_types(self.dtype, jnp.float32),
    )
    if self.bias is not None:
      y = y + self.bias[...]
    return y


class FrozenBatchNorm(nnx.Module):
  """Batch norm with fixed statistics, stored folded as a per-channel affine y = x * scale + bias.

  `scale` and `bias` are ordinary `nnx.Param`s (initialised to 1 and 0); "frozen" means that no
  batch statistics are computed or kept. Load a trained batch norm with `FrozenBatchNorm.fold`.
  """

  def __init__(self, num_features: int):
    """Builds the layer.

    Args:
      num_features: channels C.
    """
    self.scale = nnx.Param(jnp.ones((num_features,), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))

  @staticmethod
  def fold(gamma, beta, mean, var, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Folds batch-norm parameters and running statistics into (scale, bias).

    gamma * (x - mean) / sqrt(var + eps) + beta = x * scale + bias.

    Args:
      gamma: batch-norm weight, (C,).
      beta: batch-norm bias, (C,).
      mean: running mean, (C,).
      var: running variance, (C,).
      eps: the batch norm's epsilon (PyTorch default 1e-5).

    Returns:
      (scale, bias), each (C,) float32 numpy arrays.
    """
    gamma, beta, mean, var = (np.asarray(a, np.float64) for a in (gamma, beta, mean, var))
    scale = gamma / np.sqrt(var + eps)
    bias = beta - mean * scale
    return scale.astype(np.float32), bias.astype(np.float32)

  def __call__(self, x: Array) -> Array:
    """Applies the affine.

    Args:
      x: (N, H, W, C).

    Returns:
      (N, H, W, C) float32.
    """
    return x.astype(jnp.float32) * self.scale[...] + self.bias[...]


def group_norm_groups(channels: int, max_groups: int = 32) -> int:
  """Number of GroupNorm groups: 32 where it divides C, else the largest divisor of C that keeps
  at least 2 channels per group (1 group for a single channel)."""
  groups = max(1, min(max_groups, channels // 2))
  while channels % groups:
    groups -= 1
  return groups


def make_norm(norm: str, channels: int, *, rngs: nnx.Rngs) -> nnx.Module:
  """Builds a normalisation layer by name.

  Args:
    norm: "frozen_bn" or "group_norm".
    channels: channels C.
    rngs: initialisation keys (GroupNorm takes them; its init is deterministic).

  Returns:
    A module mapping (N, H, W, C) to (N, H, W, C) float32.
  """
  if norm == "frozen_bn":
    return FrozenBatchNorm(channels)
  if norm == "group_norm":
    # PyTorch GroupNorm's epsilon, so that GN-trained checkpoints load unchanged.
    return nnx.GroupNorm(
      channels,
      num_groups=group_norm_groups(channels),
      epsilon=1e-5,
      dtype=jnp.float32,
      rngs=rngs,
    )
  raise ValueError(f"unknown norm {norm!r}; choose one of {NORMS}")


class ConvNormAct(nnx.Module):
  """Conv (no bias) -> norm -> optional ReLU; the output is stored in the compute dtype."""

  def __init__(
    self,
    in_channels: int,
    out_channels: int,
    kernel_size: int,
    *,
    rngs: nnx.Rngs,
    stride: int = 1,
    norm: str = "frozen_bn",
    relu: bool = True,
    dtype=jnp.float32,
  ):
    """Builds the layer.

    Args:
      in_channels: input channels C_in.
      out_channels: output channels C_out.
      kernel_size: square kernel size.
      rngs: parameter initialisation keys.
      stride: spatial stride.
      norm: "frozen_bn" or "group_norm".
      relu: apply a ReLU after the norm.
      dtype: compute dtype.
    """
    self.conv = Conv(in_channels, out_channels, kernel_size, stride=stride, dtype=dtype, rngs=rngs)
    self.norm = make_norm(norm, out_channels, rngs=rngs)
    self.relu = relu
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    """Args: x: (N, H, W, C_in). Returns: (N, H', W', C_out) in the compute dtype."""
    y = self.norm(self.conv(x))
    if self.relu:
      y = jax.nn.relu(y)
    return y.astype(self.dtype)


def max_pool_3x3_s2(x: Array, *, ceil_mode: bool) -> Array:
  """3x3 stride-2 max pooling to (N, ceil(H/2), ceil(W/2), C).

  ceil_mode=False is PyTorch's `MaxPool2d(3, 2, padding=1)` (ResNet stem). ceil_mode=True is
  PyTorch's `MaxPool2d(3, 2, ceil_mode=True)` (VoVNet between stages) for even H and W; for odd
  sizes PyTorch drops the last column (floor(H/2)), here a last window covering the edge is kept
  so that every backbone's output is (ceil(H/32), ceil(W/32)).

  Args:
    x: (N, H, W, C).
    ceil_mode: no left padding and right padding up to the ceil(H/2) output (VoVNet), versus one
      pixel of padding on both sides (ResNet).

  Returns:
    (N, ceil(H/2), ceil(W/2), C), same dtype as x.
  """

  def pads(size: int) -> tuple[int, int]:
    if not ceil_mode:
      return (1, 1)
    out = -(-size // 2)
    return (0, max(0, 2 * (out - 1) + 3 - size))

  _, h, w, _ = x.shape
  return jax.lax.reduce_window(
    x,
    jnp.array(-jnp.inf, x.dtype),
    jax.lax.max,
    window_dimensions=(1, 3, 3, 1),
    window_strides=(1, 2, 2, 1),
    padding=((0, 0), pads(h), pads(w), (0, 0)),
  )


def normalize_images(images: Array, dtype) -> Array:
  """ImageNet mean/std normalisation.

  Args:
    images: RGB images in [0, 255], (N, H, W, 3), uint8 or float.
    dtype: dtype of the result.

  Returns:
    (N, H, W, 3) normalised images in `dtype`.
  """
  if images.ndim != 4 or images.shape[-1] != 3:
    raise ValueError(f"images must be RGB (N, H, W, 3); got shape {images.shape}")
  x = images.astype(jnp.float32)
  x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
  return x.astype(dtype)


# ----------------------------------------------------------------------------- VoVNet


class EffectiveSE(nnx.Module):
  """eSE channel attention: x * hard_sigmoid(W mean_HW(x) + b), one 1x1 conv (no reduction)."""

  def __init__(self, channels: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
    """Builds the layer.

    Args:
      channels: channels C.
      rngs: parameter initialisation keys.
      dtype: compute dtype.
    """
    self.fc = Conv(channels, channels, 1, use_bias=True, dtype=dtype, rngs=rngs)
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    """Args: x: (N, H, W, C). Returns: (N, H, W, C) in the compute dtype."""
    pooled = jnp.mean(x.astype(jnp.float32), axis=(1, 2), keepdims=True)
    gate = jax.nn.relu6(self.fc(pooled) + 3.0) / 6.0
    return (x.astype(jnp.float32) * gate).astype(self.dtype)


class OSABlock(nnx.Module):
  """One-shot aggregation block of VoVNetV2.

  `layers_per_block` 3x3 convs in a chain; the block input and every conv output are concatenated
  once and fused by a 1x1 conv, then eSE; non-first blocks of a stage add the identity.
  """

  def __init__(
    self,
    in_channels: int,
    stage_channels: int,
    out_channels: int,
    *,
    rngs: nnx.Rngs,
    layers_per_block: int = 5,
    identity: bool = False,
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the block.

    Args:
      in_channels: input channels C_in.
      stage_channels: channels of each 3x3 conv.
      out_channels: output channels of the 1x1 aggregation conv (equals C_in when identity).
      rngs: parameter initialisation keys.
      layers_per_block: number of 3x3 convs.
      identity: add the block input to the output.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype.
    """
    if identity and in_channels != out_channels:
      raise ValueError(
        f"identity needs in_channels == out_channels; got {in_channels}, {out_channels}"
      )
    chans = [in_channels] + [stage_channels] * layers_per_block
    self.layers = nnx.List(
      [ConvNormAct(c, stage_channels, 3, norm=norm, dtype=dtype, rngs=rngs) for c in chans[:-1]]
    )
    self.concat = ConvNormAct(sum(chans), out_channels, 1, norm=norm, dtype=dtype, rngs=rngs)
    self.ese = EffectiveSE(out_channels, dtype=dtype, rngs=rngs)
    self.identity = identity
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    """Args: x: (N, H, W, C_in). Returns: (N, H, W, C_out) in the compute dtype."""
    outputs = [x]
    y = x
    for layer in self.layers:
      y = layer(y)
      outputs.append(y)
    y = self.ese(self.concat(jnp.concatenate(outputs, axis=-1)))
    if self.identity:
      y = (y.astype(jnp.float32) + x.astype(jnp.float32)).astype(self.dtype)
    return y


class VoVNet(nnx.Module):
  """VoVNetV2 trunk (stem + 4 OSA stages); the defaults are VoVNet-99-eSE (V2-99).

  Matches the layout of the VoVNetV2 reference code (vovnet-detectron2, as used by CenterMask,
  DD3D, DETR3D and BEVFormer): stem 3x3 convs 64 (stride 2), 64, 128 (stride 2); stage i has
  `blocks_per_stage[i]` OSA blocks of `layers_per_block` 3x3 convs with `stage_channels[i]`
  channels and `out_channels[i]` outputs; a 3x3 stride-2 ceil-mode max pool precedes stages 3-5;
  every OSA block carries eSE (the reference code builds eSE in all blocks, which its pretrained
  checkpoints contain). Output stride 32.
  """

  def __init__(
    self,
    *,
    rngs: nnx.Rngs,
    stem_channels: Sequence[int] = (64, 64, 128),
    stage_channels: Sequence[int] = (128, 160, 192, 224),
    out_channels: Sequence[int] = (256, 512, 768, 1024),
    blocks_per_stage: Sequence[int] = (1, 3, 9, 3),
    layers_per_block: int = 5,
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the trunk.

    Args:
      rngs: parameter initialisation keys.
      stem_channels: channels of the three stem convs (strides 2, 1, 2).
      stage_channels: 3x3 conv channels of each of the 4 stages.
      out_channels: output channels of each of the 4 stages.
      blocks_per_stage: OSA blocks per stage.
      layers_per_block: 3x3 convs per OSA block.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype (float32 or bfloat16).
    """
    if not len(stage_channels) == len(out_channels) == len(blocks_per_stage) == 4:
      raise ValueError("stage_channels, out_channels and blocks_per_stage need 4 entries each")
    kw = dict(norm=norm, dtype=dtype, rngs=rngs)
    s0, s1, s2 = stem_channels
    self.stem = nnx.List(
      [
        ConvNormAct(3, s0, 3, stride=2, **kw),
        ConvNormAct(s0, s1, 3, **kw),
        ConvNormAct(s1, s2, 3, stride=2, **kw),
      ]
    )
    stages = []
    in_ch = s2
    for conv_ch, out_ch, n_blocks in zip(
      stage_channels, out_channels, blocks_per_stage, strict=True
    ):
      blocks = [OSABlock(in_ch, conv_ch, out_ch, layers_per_block=layers_per_block, **kw)]
      blocks += [
        OSABlock(out_ch, conv_ch, out_ch, layers_per_block=layers_per_block, identity=True, **kw)
        for _ in range(n_blocks - 1)
      ]
      stages.append(nnx.List(blocks))
      in_ch = out_ch
    self.stages = nnx.List(stages)
    self.out_channels = int(out_channels[-1])
    self.stride = 32
    self.dtype = dtype

  def __call__(self, images: Array) -> Array:
    """Extracts features.

    Args:
      images: RGB images in [0, 255], (N, H, W, 3), uint8 or float.

    Returns:
      features, (N, ceil(H/32), ceil(W/32), out_channels) float32.
    """
    x = normalize_images(images, self.dtype)
    for layer in self.stem:
      x = layer(x)
    for i, stage in enumerate(self.stages):
      if i > 0:
        x = max_pool_3x3_s2(x, ceil_mode=True)
      for block in stage:
        x = block(x)
    return x.astype(jnp.float32)


# ----------------------------------------------------------------------------- ResNet


class BasicBlock(nnx.Module):
  """ResNet basic block: two 3x3 convs, projection shortcut (1x1 conv + norm) where the shape
  changes, ReLU after the sum."""

  def __init__(
    self,
    in_channels: int,
    out_channels: int,
    *,
    rngs: nnx.Rngs,
    stride: int = 1,
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the block.

    Args:
      in_channels: input channels C_in.
      out_channels: output channels C_out.
      rngs: parameter initialisation keys.
      stride: stride of the first conv and of the shortcut.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype.
    """
    kw = dict(norm=norm, dtype=dtype, rngs=rngs)
    self.conv1 = ConvNormAct(in_channels, out_channels, 3, stride=stride, **kw)
    self.conv2 = ConvNormAct(out_channels, out_channels, 3, relu=False, **kw)
    if stride != 1 or in_channels != out_channels:
      self.downsample = ConvNormAct(in_channels, out_channels, 1, stride=stride, relu=False, **kw)
    else:
      self.downsample = None
    self.dtype = dtype

  def __call__(self, x: Array) -> Array:
    """Args: x: (N, H, W, C_in). Returns: (N, ceil(H/stride), ceil(W/stride), C_out)."""
    shortcut = x if self.downsample is None else self.downsample(x)
    y = self.conv2(self.conv1(x))
    return jax.nn.relu(y.astype(jnp.float32) + shortcut.astype(jnp.float32)).astype(self.dtype)


class ResNet(nnx.Module):
  """ResNet trunk with basic blocks (torchvision layout, no classifier); defaults are ResNet-34:
  7x7 stride-2 stem + 3x3 stride-2 max pool, layers (3, 4, 6, 3), widths 64..512, stride 32."""

  def __init__(
    self,
    *,
    rngs: nnx.Rngs,
    blocks_per_layer: Sequence[int] = (3, 4, 6, 3),
    widths: Sequence[int] = (64, 128, 256, 512),
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the trunk.

    Args:
      rngs: parameter initialisation keys.
      blocks_per_layer: basic blocks in each of the 4 layers.
      widths: channels of each of the 4 layers.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype (float32 or bfloat16).
    """
    kw = dict(norm=norm, dtype=dtype, rngs=rngs)
    self.stem = ConvNormAct(3, widths[0], 7, stride=2, **kw)
    layers = []
    in_ch = widths[0]
    for i, (n_blocks, width) in enumerate(zip(blocks_per_layer, widths, strict=True)):
      stride = 1 if i == 0 else 2
      blocks = [BasicBlock(in_ch, width, stride=stride, **kw)]
      blocks += [BasicBlock(width, width, **kw) for _ in range(n_blocks - 1)]
      layers.append(nnx.List(blocks))
      in_ch = width
    self.layers = nnx.List(layers)
    self.out_channels = int(widths[-1])
    self.stride = 32
    self.dtype = dtype

  def __call__(self, images: Array) -> Array:
    """Extracts features.

    Args:
      images: RGB images in [0, 255], (N, H, W, 3), uint8 or float.

    Returns:
      features, (N, ceil(H/32), ceil(W/32), out_channels) float32.
    """
    x = self.stem(normalize_images(images, self.dtype))
    x = max_pool_3x3_s2(x, ceil_mode=False)
    for layer in self.layers:
      for block in layer:
        x = block(x)
    return x.astype(jnp.float32)


# ----------------------------------------------------------------------------- tiny CNN


class TinyCNN(nnx.Module):
  """A few strided 3x3 convs for tests and CPU demos.

  log2(stride) conv-norm-ReLU layers of stride 2 with channels width, ..., width, 2 width,
  4 width; out_channels = 4 width.
  """

  def __init__(
    self,
    *,
    rngs: nnx.Rngs,
    width: int = 32,
    stride: int = 32,
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the network.

    Args:
      rngs: parameter initialisation keys.
      width: channels of the first layer.
      stride: output stride, 8, 16 or 32.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype (float32 or bfloat16).
    """
    if stride not in (8, 16, 32):
      raise ValueError(f"tiny backbone stride must be 8, 16 or 32; got {stride}")
    if width < 1:
      raise ValueError(f"width must be positive; got {width}")
    n_layers = int(math.log2(stride))
    chans = [width] * (n_layers - 2) + [2 * width, 4 * width]
    ins = [3] + chans[:-1]
    self.layers = nnx.List(
      [
        ConvNormAct(c_in, c_out, 3, stride=2, norm=norm, dtype=dtype, rngs=rngs)
        for c_in, c_out in zip(ins, chans, strict=True)
      ]
    )
    self.out_channels = 4 * width
    self.stride = stride
    self.dtype = dtype

  def __call__(self, images: Array) -> Array:
    """Extracts features.

    Args:
      images: RGB images in [0, 255], (N, H, W, 3), uint8 or float.

    Returns:
      features, (N, ceil(H/stride), ceil(W/stride), out_channels) float32.
    """
    x = normalize_images(images, self.dtype)
    for layer in self.layers:
      x = layer(x)
    return x.astype(jnp.float32)


class RasterStem(nnx.Module):
  """A small conv stem for ground-truth BEV rasters (`perception="bev_raster"`, for analysis).

  Four 3x3 conv-norm-ReLU layers, strides 1, 2, 2, 1, channels width, 2 width, 4 width,
  4 width: output stride 4, so a 0.5 m raster gives 2 m features (a pedestrian still covers a
  cell). The input channels are {0, 1} masks, used as they are (no image normalisation).
  """

  def __init__(
    self,
    *,
    in_channels: int,
    rngs: nnx.Rngs,
    width: int = 32,
    norm: str = "frozen_bn",
    dtype=jnp.float32,
  ):
    """Builds the stem.

    Args:
      in_channels: raster channels C.
      rngs: parameter initialisation keys.
      width: channels of the first layer.
      norm: "frozen_bn" or "group_norm".
      dtype: compute dtype.
    """
    if in_channels < 1 or width < 1:
      raise ValueError(f"in_channels and width must be positive; got {in_channels}, {width}")
    chans = [width, 2 * width, 4 * width, 4 * width]
    strides = [1, 2, 2, 1]
    ins = [in_channels] + chans[:-1]
    self.layers = nnx.List(
      [
        ConvNormAct(c_in, c_out, 3, stride=st, norm=norm, dtype=dtype, rngs=rngs)
        for c_in, c_out, st in zip(ins, chans, strides, strict=True)
      ]
    )
    self.in_channels = in_channels
    self.out_channels = 4 * width
    self.stride = 4
    self.dtype = dtype

  def __call__(self, rasters: Array) -> Array:
    """rasters: (N, Hr, Wr, C) {0, 1} -> features (N, ceil(Hr/4), ceil(Wr/4), 4 width) float32."""
    if rasters.ndim != 4 or rasters.shape[-1] != self.in_channels:
      raise ValueError(f"rasters must be (N, H, W, {self.in_channels}); got shape {rasters.shape}")
    x = rasters.astype(self.dtype)
    for layer in self.layers:
      x = layer(x)
    return x.astype(jnp.float32)


# ----------------------------------------------------------------------------- factory


def make_backbone(
  name: str,
  *,
  rngs: nnx.Rngs,
  width: int = 32,
  norm: str = "frozen_bn",
  dtype=jnp.float32,
  stride: int = 32,
) -> nnx.Module:
  """Builds a backbone by name.

  Args:
    name: "vovnet99" (VoVNet-99-eSE, 1024 channels), "resnet34" (512 channels) or "tiny"
      (4 * width channels).
    rngs: parameter initialisation keys.
    width: first-layer width of "tiny" (the other two have fixed widths).
    norm: "frozen_bn" or "group_norm".
    dtype: compute dtype, jnp.float32 or jnp.bfloat16 (parameters are float32 either way).
    stride: output stride; 8, 16 or 32 for "tiny", 32 for the others.

  Returns:
    A module with `out_channels`, `stride` and `__call__(images (N, H, W, 3)) -> features
    (N, ceil(H/stride), ceil(W/stride), out_channels)` float32.
  """
  if norm not in NORMS:
    raise ValueError(f"unknown norm {norm!r}; choose one of {NORMS}")
  if name == "tiny":
    return TinyCNN(width=width, stride=stride, norm=norm, dtype=dtype, rngs=rngs)
  if name not in BACKBONES:
    raise ValueError(f"unknown backbone {name!r}; choose one of {BACKBONES}")
  if stride != 32:
    raise ValueError(f"backbone {name!r} has output stride 32; got stride={stride}")
  if name == "vovnet99":
    return VoVNet(norm=norm, dtype=dtype, rngs=rngs)
  return ResNet(norm=norm, dtype=dtype, rngs=rngs)


def backbone_flops(
  name: str, image_hw: tuple[int, int], width: int = 32, stride: int = 32
) -> float:
  """Forward FLOPs of one image, from XLA's cost analysis of the lowered (uncompiled) program.

  No parameters are allocated: the backbone is built abstractly with `nnx.eval_shape`.

  Args:
    name: backbone name, as for `make_backbone`.
    image_hw: (H, W) of the image.
    width: width of "tiny".
    stride: output stride of "tiny".

  Returns:
    Floating-point operations of one forward pass on a (1, H, W, 3) image (a multiply-add
    counts as 2).
  """
  abstract = nnx.eval_shape(
    lambda: make_backbone(name, width=width, stride=stride, rngs=nnx.Rngs(0))
  )
  graphdef, params = nnx.split(abstract)

  def forward(params, images):
    return nnx.merge(graphdef, params)(images)

  images = jax.ShapeDtypeStruct((1, *image_hw, 3), jnp.float32)
  cost = jax.jit(forward).lower(params, images).cost_analysis()
  if isinstance(cost, list):
    cost = cost[0]
  return float(cost["flops"])
