"""Scorer training on a tiny world: the pure step and a short loop that lowers the loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from drivefuture_jax.data.cache import FeatureCache, build_cache
from drivefuture_jax.data.features import FeatureSettings
from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.scorer import model, targets, training
from drivefuture_jax.training.state import TrainState

from .test_model import TINY
from .test_targets import small_vocabulary

SETTINGS = FeatureSettings(
  image_size=(32, 128), bev_size=(16, 32), bev_pixel_size=2.0, num_agents=4
)


@pytest.fixture(scope="module")
def scorer_data(tiny_world, tmp_path_factory):
  """Feature cache + targets of the tiny world's training split, and the vocabulary."""
  mp = pytest.MonkeyPatch()
  for k, val in tiny_world.items():
    mp.setenv(k, val)
  paths = NavsimPaths.from_env()
  root = tmp_path_factory.mktemp("scorer_data")
  build_cache("synthetic_train", SETTINGS, root / "cache", 0, paths=paths, progress=False)
  vocab = small_vocabulary(24, seed=3)
  report = targets.build_targets(
    "synthetic_train", vocab, targets_dir=root / "targets", paths=paths, progress=False
  )
  assert not report.failed, report.failed
  data = training.ScorerData(
    FeatureCache(root / "cache", split="synthetic_train"), targets.TargetStore(root / "targets")
  )
  yield data, vocab
  mp.undo()


def test_data_joins_cache_and_targets(scorer_data):
  data, vocab = scorer_data
  assert len(data) >= 8
  batch = data.batch(data.tokens[:3])
  assert batch["images"].shape[:3] == (3, 2, 2) and batch["images"].dtype == np.uint8
  assert batch["trajectory"].shape == (3, 8, 3)
  assert batch["targets"]["ego_progress"].shape == (3, vocab.size)
  epoch0 = [b["status"] for b in data.batches(4, seed=0, epoch=0)]
  again = [b["status"] for b in data.batches(4, seed=0, epoch=0)]
  other = [b["status"] for b in data.batches(4, seed=0, epoch=1)]
  assert len(epoch0) == len(data) // 4
  np.testing.assert_array_equal(np.concatenate(epoch0), np.concatenate(again))
  assert not np.array_equal(np.concatenate(epoch0), np.concatenate(other))


def test_train_step_is_pure_and_a_short_run_lowers_the_loss(scorer_data):
  data, vocab = scorer_data
  cfg = training.ScorerTrainConfig(learning_rate=2e-3, batch_size=4, epochs=100, log_every=5)
  scorer = model.build_scorer(TINY, seed=0)
  graphdef, params = nnx.split(scorer)
  v = jnp.asarray(vocab.poses)
  eval_step = jax.jit(training.make_scorer_eval_step(graphdef, config=cfg))
  held = training.to_device(data.batch(data.tokens[:8]))
  before = float(eval_step(params, held, v)["loss"])

  optimizer = training.scorer_optimizer(cfg)
  # The loop's own compiled step (it donates the state: each call gets a copy).
  step = training.jit_train_step(graphdef, config=cfg)
  state = TrainState.create(params, optimizer, seed=0, ema=False)
  copy = lambda s: jax.tree.map(jnp.copy, s)
  batch = training.to_device(next(data.batches(4, seed=0, epoch=0)))
  a, ma = step(copy(state), batch, v)
  _, mb = step(copy(state), batch, v)
  assert float(ma["loss"]) == float(mb["loss"]) and int(a.step) == 1
  _, mc = step(a, batch, v)  # the next step draws another half of the vocabulary
  assert float(mc["loss"]) != float(ma["loss"])

  final, history = training.train_scorer(scorer, data, vocab.poses, cfg, max_steps=40)
  assert int(final.step) == 40 and history[-1]["step"] == 40
  assert all(np.isfinite(h["loss"]) for h in history)
  after = float(eval_step(final.params, held, v)["loss"])
  assert after < 0.8 * before, (before, after)


def test_spearman_matches_hand_ranks():
  assert training.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
  assert training.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
  # Ties take their average rank: ranks (1.5, 1.5, 3) vs (1, 2, 3).
  assert training.spearman([0, 0, 1], [1, 2, 3]) == pytest.approx(np.sqrt(3) / 2)
  assert np.isnan(training.spearman([1, 1, 1], [1, 2, 3]))


@pytest.mark.slow
def test_trained_scorer_ranks_held_out_candidates_better_than_chance(scorer_data, tmp_path):
  """Train on synthetic_train, rank the vocabulary of synthetic_test scenes by selection score."""
  data, vocab = scorer_data
  paths = NavsimPaths.from_env()
  build_cache("synthetic_test", SETTINGS, tmp_path / "cache", 0, paths=paths, progress=False)
  targets.build_targets(
    "synthetic_test", vocab, targets_dir=tmp_path / "targets", paths=paths, progress=False
  )
  held = training.ScorerData(
    FeatureCache(tmp_path / "cache", split="synthetic_test"),
    targets.TargetStore(tmp_path / "targets"),
  )
  cfg = training.ScorerTrainConfig(learning_rate=2e-3, batch_size=4, epochs=100, log_every=50)
  scorer = model.build_scorer(TINY, seed=1)
  final, _ = training.train_scorer(scorer, data, vocab.poses, cfg, max_steps=150)
  graphdef, _ = nnx.split(scorer)
  eval_step = jax.jit(training.make_scorer_eval_step(graphdef, config=cfg))
  batch = held.batch(held.tokens)
  out = eval_step(final.params, training.to_device(batch), jnp.asarray(vocab.poses))
  shards = [held.store[t]["score"] for t in held.tokens]
  rhos = [
    training.spearman(np.asarray(out["selection_scores"][i]), shards[i])
    for i in range(len(held.tokens))
  ]
  rhos = [r for r in rhos if np.isfinite(r)]
  print(f"held-out Spearman: mean {np.mean(rhos):.3f} over {len(rhos)} scenes")
  assert rhos and np.mean(rhos) > 0.2, rhos
