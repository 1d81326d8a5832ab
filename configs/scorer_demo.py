"""CPU-sized GTRS-Dense scorer for the synthetic world (a few minutes on a laptop's CPU).

configs/demo.py (the demo planner's data settings and feature cache) with the `scorer` section of
configs/scorer_navtrain.py shrunk: a tiny CNN, width 64, 2 decoder layers, 128 vocabulary
entries for training and 64 at inference (k-means needs at least as many human trajectories:
the README demo's world, 32 logs, has 648 training scenes), batch 8, 10 epochs.
"""

import importlib.util
import pathlib

import ml_collections


def _module(name: str):
  path = pathlib.Path(__file__).with_name(name)
  spec = importlib.util.spec_from_file_location(f"config_{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def get_config() -> ml_collections.ConfigDict:
  c = _module("demo.py").get_config()
  s = c.scorer = _module("scorer_navtrain.py").scorer_section()
  s.vocab_size = 128
  s.inference_vocab_size = 64
  s.vocab_split = c.data.train_split
  s.target_workers = 2
  s.target_chunk = 256
  m = s.model
  m.backbone = "tiny"
  m.backbone_width = 16
  m.anchor_grid = tuple(c.model.anchor_grid)  # (2, 8) at the demo's 64 x 256 panoramas
  m.d_model = 64
  m.num_heads = 4
  m.ffn_dim = 128
  m.num_layers = 2
  m.attention_block = 0  # 128 + 64 candidates: one block
  m.dtype = "float32"  # bfloat16 matmuls are slower than float32 on CPUs
  t = s.train
  t.learning_rate = 5e-4
  t.batch_size = 8
  t.epochs = 10
  t.log_every = 10
  return c
