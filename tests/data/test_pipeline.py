"""Grain input pipeline over a tiny feature cache: batches, determinism, resume, eval padding."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from drivefuture_jax.data import cache as C
from drivefuture_jax.data import pipeline as P
from drivefuture_jax.training.loss import Batch

from .conftest_features import TINY_SETTINGS, make_world, world_paths

SPLIT = "synthetic_train"
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
  world = make_world(tmp_path_factory)
  cache_dir = tmp_path_factory.mktemp("cache")
  C.build_cache(SPLIT, TINY_SETTINGS, cache_dir, 0, paths=world_paths(world), progress=False)
  return C.FeatureCache(cache_dir, SPLIT)


def _tokens(iterator) -> list[list[str]]:
  return [list(batch["token"]) for batch in iterator]


def test_train_batch_matches_the_model_batch(cache):
  it = P.train_iterator(cache, global_batch_size=2, seed=0, num_epochs=1)
  batch = next(it)
  assert set(batch) == {*P.BATCH_FIELDS, "token"}
  tokens = batch.pop("token")
  assert isinstance(tokens, np.ndarray) and tokens.shape == (2,)
  model_batch = Batch(**batch)
  model_batch.validate()
  assert model_batch.images.shape == (2, 2, 2, 16, 64, 3) and model_batch.images.dtype == np.uint8
  assert model_batch.bev_labels.shape == (2, 16, 32) and model_batch.bev_labels.dtype == np.int32
  assert model_batch.has_future.dtype == np.bool_ and model_batch.status.dtype == np.float32
  assert isinstance(model_batch.images, jax.Array)
  np.testing.assert_array_equal(np.asarray(model_batch.status[1]), cache[str(tokens[1])]["status"])
  np.testing.assert_array_equal(np.asarray(model_batch.images[0]), cache[str(tokens[0])]["images"])
  extra = next(
    P.train_iterator(
      cache, global_batch_size=2, seed=0, extra_fields=("agent_states", "agent_labels")
    )
  )
  assert extra["agent_states"].shape == (2, 4, 5) and extra["agent_labels"].dtype == np.bool_
  with pytest.raises(ValueError, match="not cached"):
    P.train_dataset(cache, batch_size=2, seed=0, extra_fields=("lidar",))


def test_shuffle_is_seeded_and_reshuffled_each_epoch(cache):
  run = _tokens(P.train_iterator(cache, global_batch_size=2, seed=3, num_epochs=3))
  assert run == _tokens(P.train_iterator(cache, global_batch_size=2, seed=3, num_epochs=3))
  assert run != _tokens(P.train_iterator(cache, global_batch_size=2, seed=4, num_epochs=3))
  assert len(run) == 3 * (len(cache) // 2)  # 7 tokens: 3 batches per epoch, the 7th dropped
  assert P.steps_per_epoch(len(cache), 2, process_count=1) == 3
  epochs = [sum(run[3 * e : 3 * e + 3], []) for e in range(3)]
  for tokens in epochs:
    assert len(set(tokens)) == 6 and set(tokens) <= set(cache.tokens)
  assert epochs[0] != epochs[1] or epochs[1] != epochs[2]


def test_resume_on_the_exact_next_batch(cache):
  full = list(P.train_iterator(cache, global_batch_size=2, seed=1, num_epochs=2))
  it = P.train_iterator(cache, global_batch_size=2, seed=1, num_epochs=2, device_prefetch=2)
  for _ in range(4):  # into the second epoch
    next(it)
  state = json.loads(json.dumps(it.get_state()))
  resumed = P.train_iterator(cache, global_batch_size=2, seed=1, num_epochs=2)
  resumed.set_state(state)
  rest = list(resumed)
  assert len(rest) == len(full) - 4
  for a, b in zip(rest, full[4:], strict=True):
    assert list(a["token"]) == list(b["token"])
    np.testing.assert_array_equal(np.asarray(a["images"]), np.asarray(b["images"]))
  # The original iterator continues with the same batches after saving its state.
  assert _tokens(it) == _tokens(rest)


def test_eval_pads_with_a_validity_mask(cache):
  batches = list(P.eval_iterator(cache, global_batch_size=4))
  assert len(batches) == 2 and all(set(b) == {*P.BATCH_FIELDS, "token", "valid"} for b in batches)
  valid = np.concatenate([np.asarray(b["valid"]) for b in batches])
  tokens = np.concatenate([b["token"] for b in batches])
  assert valid.tolist() == [True] * 7 + [False]
  assert tokens[valid].tolist() == cache.tokens and tokens[~valid].tolist() == [""]
  assert batches[1]["images"].shape[0] == 4


def test_processes_read_disjoint_shards(cache):
  shards = [
    sum(
      _tokens(
        P.train_iterator(
          cache, global_batch_size=2, seed=0, num_epochs=1, process_index=p, process_count=2
        )
      ),
      [],
    )
    for p in range(2)
  ]
  # 7 tokens cut to 6: 3 per process, batches of 2 / 2 processes = 1.
  assert len(shards[0]) == len(shards[1]) == 3 and not set(shards[0]) & set(shards[1])
  assert P.steps_per_epoch(len(cache), 2, process_count=2) == 3  # batches each process reads
  assert P.steps_per_epoch(len(cache), 4, process_count=2) == 1
  evals = [
    list(P.eval_dataset(cache, batch_size=2, process_index=p, process_count=2)) for p in range(2)
  ]
  assert len(evals[0]) == len(evals[1]) == 2  # 7 tokens padded to 8 = 2 processes x 2 x 2
  seen = [t for e in evals for b in e for t, v in zip(b["token"], b["valid"], strict=True) if v]
  assert sorted(seen) == sorted(cache.tokens)
  with pytest.raises(ValueError, match="divisible"):
    P.train_iterator(cache, global_batch_size=3, seed=0, process_index=0, process_count=2)
  with pytest.raises(ValueError, match="fewer than one batch"):
    P.train_dataset(cache, batch_size=8, seed=0, process_index=0, process_count=1)


def test_worker_processes_give_the_same_batches_and_resume(cache):
  want = _tokens(P.train_iterator(cache, global_batch_size=2, seed=2, num_epochs=2))
  it = P.train_iterator(cache, global_batch_size=2, seed=2, num_epochs=2, num_workers=1)
  try:
    got = [list(next(it)["token"]) for _ in range(2)]
    state = it.get_state()
  finally:
    it.close()
  resumed = P.train_iterator(cache, global_batch_size=2, seed=2, num_epochs=2, num_workers=1)
  try:
    resumed.set_state(state)
    got += _tokens(resumed)
  finally:
    resumed.close()
  assert got == want


def test_batch_is_sharded_on_the_data_axis(cache):
  script = textwrap.dedent(
    f"""
    import jax, numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    from drivefuture_jax.data.cache import FeatureCache
    from drivefuture_jax.data import pipeline
    mesh = Mesh(np.array(jax.devices()), ("data",))
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    cache = FeatureCache({str(cache.cache_dir)!r}, {SPLIT!r})
    batch = next(pipeline.train_iterator(cache, global_batch_size=4, seed=0, sharding=sharding))
    for key in pipeline.BATCH_FIELDS:
      shards = batch[key].addressable_shards
      assert batch[key].sharding == sharding and len(shards) == 2, key
      assert shards[0].data.shape[0] == 2, key
    print("ok", batch["images"].shape)
    """
  )
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
  result = subprocess.run(
    [sys.executable, "-c", script], env=env, capture_output=True, text=True, cwd=ROOT, timeout=120
  )
  assert result.returncode == 0, result.stderr[-2000:]
  assert "ok (4, 2, 2, 16, 64, 3)" in result.stdout
