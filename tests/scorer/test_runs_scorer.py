"""The scorer configs and their mapping to the library's settings (drivefuture_jax.runs.scorer)."""

import importlib.util
import pathlib

import pytest

from drivefuture_jax.runs import scorer as runs_scorer
from drivefuture_jax.scorer.loss import LossWeights
from drivefuture_jax.scorer.select import SelectionWeights

CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"


def _config(name):
  spec = importlib.util.spec_from_file_location(f"cfg_{name}", CONFIGS / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def test_navtrain_config_is_the_gtrs_recipe():
  s = runs_scorer.scorer_settings(_config("scorer_navtrain"))
  m, t = s.model, s.train
  assert (m.d_model, m.num_heads, m.ffn_dim, m.num_layers) == (256, 8, 1024, 3)
  assert (m.num_poses, m.context, m.decoder_self_attention) == (40, "image", True)
  assert (t.learning_rate, t.optimizer, t.batch_size, t.epochs) == (2e-4, "adam", 22, 20)
  assert (t.vocab_keep, t.sigma) == (0.5, 0.5)
  assert t.weights == LossWeights()
  assert (t.weights.time_to_collision_within_bound, t.weights.driving_direction_compliance) == (
    4.0,
    1.0,
  )
  assert s.selection == SelectionWeights()
  assert (s.vocabulary.vocab_size, s.vocabulary.inference_vocab_size) == (16384, 8192)
  assert s.vocabulary.vocab_file is None and s.vocabulary.targets_dir is None
  assert s.candidates == "proposals"
  assert s.targets.scorer.version == "v2"


def test_demo_config_is_cpu_sized_and_on_the_demo_data():
  c = _config("scorer_demo")
  s = runs_scorer.scorer_settings(c)
  assert s.model.backbone == "tiny" and s.model.dtype == "float32"
  assert s.vocabulary.vocab_size <= 512 and s.vocabulary.vocab_split == c.data.train_split
  assert s.model.anchor_grid == tuple(c.model.anchor_grid)
  assert s.train.batch_size * 4 <= 64


def test_bad_fields_name_the_section():
  c = _config("scorer_demo")
  c.scorer.candidates = "everything"
  with pytest.raises(ValueError, match="proposals\\+vocab"):
    runs_scorer.candidates(c)
  c = _config("scorer_demo")
  c.scorer.model.widht = 3
  with pytest.raises(ValueError, match="scorer.model has unknown fields \\['widht'\\]"):
    runs_scorer.model_config(c)
  c = _config("scorer_demo")
  c.scorer.model.num_views = 1
  with pytest.raises(ValueError, match="feature cache"):
    runs_scorer.model_config(c)
  c = _config("scorer_demo")
  c.scorer.train.weights.nc = 1.0
  with pytest.raises(ValueError, match="scorer.train.weights"):
    runs_scorer.train_config(c)
  c = _config("scorer_demo")
  del c.scorer
  with pytest.raises(KeyError, match="scorer_navtrain.py"):
    runs_scorer.scorer_settings(c)


def test_command_line_overrides_reach_the_settings():
  from drivefuture_jax.runs.configs import load_config

  c = load_config(
    CONFIGS / "scorer_demo.py", ["scorer.train.epochs=3", "scorer.candidates=proposals+vocab"]
  )
  s = runs_scorer.scorer_settings(c)
  assert (s.train.epochs, s.candidates) == (3, "proposals+vocab")
