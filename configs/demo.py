"""CPU-sized DriveFuture for the synthetic world: the paper's structure at small widths and images.

Used by the end-to-end demo; `configs/demo.py:tiny` is the size the tests run (the whole model
compiles in seconds, train.py and evaluate.py finish in seconds). Same code path as
configs/navtrain.py.
"""

import importlib.util
import pathlib

import ml_collections


def _navtrain() -> ml_collections.ConfigDict:
  path = pathlib.Path(__file__).with_name("navtrain.py")
  spec = importlib.util.spec_from_file_location("navtrain_config", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def get_config(variant: str | None = None) -> ml_collections.ConfigDict:
  if variant not in VARIANTS:
    raise ValueError(f"configs/demo.py has the variants {sorted(v for v in VARIANTS if v)}")
  c = _navtrain()
  m = c.model
  m.backbone = "tiny"
  m.dtype = "float32"  # bfloat16 matmuls are slower than float32 on CPUs
  m.backbone_width = 16
  m.image_size = (64, 256)
  m.anchor_grid = (2, 8)
  m.bev_grid = (4, 4)
  m.bev_layers = 1
  m.d_model = 64
  m.num_heads = 4
  m.ffn_dim = 128
  m.bev_size = (32, 64)
  m.wm_queries = 8
  m.wm_layers = 2
  m.wm_ffn_dim = 128
  m.dit_layers = 2
  m.dit_heads = 4
  c.sampler.num_proposals = 16
  c.sampler.num_steps = 100
  # Measured (docs/design.md, choice 12): one (timestep, noise) draw per scene left the planner
  # under-trained at any length we could afford; 16 draws, lr 1e-3 with warm-up and cosine
  # decay, and 20 epochs of the demo's 32-log world (1,620 steps) beat constant velocity by 20-26
  # EPDMS points on both perception paths, where 8 logs overfit and 10 epochs fall short.
  c.train.epochs = 20
  c.train.batch_size = 8  # per device
  c.train.grad_accum = 1
  c.train.noise_samples = 16
  c.train.learning_rate = 1e-3
  c.train.warmup_steps = 100
  c.train.cosine_decay = True
  c.train.ema_decay = (
    0.995  # diffusion samples from EMA weights are much smoother after short training
  )
  c.train.log_every = 10
  c.train.checkpoint_every_epochs = 10
  c.data.train_split = "synthetic_train"
  c.data.test_split = "synthetic_test"
  c.data.num_workers = 0
  c.data.cache_workers = 2
  c.data.bev_pixel_size = 1.0  # 32 x 64 cells cover the same 32 m x 64 m as navtrain
  # bev_raster: 1 m cells over navtrain's 48 m x 64 m (a 0.5 m raster's step takes 1.7x as long
  # here; a pedestrian still marks its cell)
  c.data.raster_size = (48, 64)
  c.data.raster_pixel_size = 1.0
  c.model.raster_anchor_grid = (12, 16)
  if variant == "tiny":
    _tiny(c)
  return c


def _tiny(c: ml_collections.ConfigDict) -> None:
  """Test size: small images and widths, few proposals and steps, one log line per step."""
  m = c.model
  m.image_size = (32, 128)
  m.anchor_grid = (1, 4)
  m.backbone_width = 8
  m.d_model = 32
  m.num_heads = 4
  m.ffn_dim = 64
  m.wm_ffn_dim = 64
  m.bev_grid = (2, 2)
  m.bev_size = (8, 16)
  m.wm_queries = 4
  c.data.bev_pixel_size = 4.0
  c.data.raster_size = (24, 32)  # bev_raster: 2 m cells, the same 48 m x 64 m
  c.data.raster_pixel_size = 2.0
  c.model.raster_anchor_grid = (6, 8)
  c.data.cache_workers = 0
  c.sampler.num_proposals = 6
  c.sampler.num_steps = 10
  c.train.batch_size = 2
  c.train.noise_samples = 2
  c.train.warmup_steps = 0  # tests train a few steps
  c.train.log_every = 1


VARIANTS = (None, "tiny")
