"""Targets: equal to the project's PDM scorer on the same trajectories; resumable shards."""

import numpy as np
import pytest

from drivefuture_jax.data.paths import NavsimPaths
from drivefuture_jax.data.splits import resolve_split
from drivefuture_jax.metrics.pdm import scorer as pdm_scorer
from drivefuture_jax.metrics.pdm import split_caches
from drivefuture_jax.scorer import METRICS, targets
from drivefuture_jax.scorer.select import interpolate_to_10hz
from drivefuture_jax.scorer.vocab import Vocabulary


def small_vocabulary(v=12, seed=0):
  """Straight, curving, stopping and reversing trajectories (some collide, leave the road...)."""
  rng = np.random.default_rng(seed)
  t = np.arange(1, 9) * 0.5
  speed = rng.uniform(-2, 14, (v, 1))
  curvature = rng.uniform(-0.15, 0.15, (v, 1))
  s = speed * t
  heading = curvature * s
  x = np.where(np.abs(curvature) > 1e-6, np.sin(heading) / curvature, s)
  y = np.where(np.abs(curvature) > 1e-6, (1 - np.cos(heading)) / curvature, 0.0)
  knots = np.stack([x, y, heading], -1)
  return Vocabulary(poses=interpolate_to_10hz(knots), split="hand", seed=seed, num_source=v)


@pytest.fixture
def world_paths(tiny_world, monkeypatch):
  for k, val in tiny_world.items():
    monkeypatch.setenv(k, val)
  return NavsimPaths.from_env()


def test_two_class_maps_half_to_zero():
  np.testing.assert_array_equal(targets.two_class([0.0, 0.5, 1.0]), [0.0, 0.0, 1.0])


def test_targets_equal_the_pdm_scorer_and_resume(world_paths, tmp_path):
  split = resolve_split("synthetic_train", world_paths)
  tokens = split.scene_loader(world_paths, sensors=False).tokens[:2]
  vocab = small_vocabulary()
  out = tmp_path / "targets"
  settings = targets.TargetSettings(chunk=5)  # several scorer calls per scene
  report = targets.build_targets(
    split,
    vocab,
    targets_dir=out,
    settings=settings,
    paths=world_paths,
    tokens=tokens,
    progress=False,
  )
  assert (report.built, report.reused, report.failed) == (2, 0, {})
  caches = split_caches.build_metric_caches(
    split.scene_loader(world_paths, sensors=False),
    version="v2",
    paths=world_paths,
    tokens=tokens,
    progress=False,
  )
  store = targets.TargetStore(out, vocab)
  assert sorted(store.tokens) == sorted(tokens)
  seen = {k: set() for k in METRICS}
  for token in tokens:
    direct = pdm_scorer.score(caches.load(token), vocab.poses_2hz)
    got = store[token]
    for k in METRICS:
      want = direct[k]
      if k in ("no_at_fault_collisions", "driving_direction_compliance"):
        want = np.where(want == 0.5, 0.0, want)
      np.testing.assert_allclose(got[k], want, atol=1e-6, err_msg=k)
      seen[k].update(np.unique(got[k]).tolist())
    np.testing.assert_allclose(got["score"], direct["score"], atol=1e-6)
    assert got["no_at_fault_collisions"].dtype == np.uint8
  # The vocabulary is varied enough to make violations as well as passes.
  assert {0, 1} <= seen["drivable_area_compliance"]

  # Resume: finished shards are skipped; a missing or broken one is rebuilt.
  first, second = (store.path(t) for t in tokens)
  stamp = first.stat().st_mtime_ns
  second.unlink()
  again = targets.build_targets(
    split,
    vocab,
    targets_dir=out,
    settings=settings,
    paths=world_paths,
    tokens=tokens,
    progress=False,
  )
  assert (again.built, again.reused) == (1, 1)
  assert first.stat().st_mtime_ns == stamp
  second.write_bytes(b"half a file")
  assert not targets.shard_is_done(second, vocab.content_hash())
  third = targets.build_targets(
    split,
    vocab,
    targets_dir=out,
    settings=settings,
    paths=world_paths,
    tokens=tokens,
    progress=False,
  )
  assert (third.built, third.reused) == (1, 1)
  np.testing.assert_array_equal(
    targets.TargetStore(out)[tokens[1]]["score"], store[tokens[1]]["score"]
  )

  # Another vocabulary is refused in the same folder, and by the store.
  other = small_vocabulary(seed=1)
  with pytest.raises(targets.TargetsError, match="another vocabulary"):
    targets.build_targets(split, other, targets_dir=out, paths=world_paths, progress=False)
  with pytest.raises(targets.TargetsError, match="another vocabulary"):
    targets.TargetStore(out, other)


@pytest.mark.slow
def test_targets_in_worker_processes(world_paths, tmp_path):
  split = resolve_split("synthetic_train", world_paths)
  tokens = split.scene_loader(world_paths, sensors=False).tokens[:3]
  vocab = small_vocabulary(6)
  report = targets.build_targets(
    split,
    vocab,
    targets_dir=tmp_path,
    paths=world_paths,
    tokens=tokens,
    workers=2,
    progress=False,
  )
  assert report.built == 3 and not report.failed
  inline = targets.build_targets(
    split,
    vocab,
    targets_dir=tmp_path / "inline",
    paths=world_paths,
    tokens=tokens,
    progress=False,
  )
  for token in tokens:
    a, b = targets.load_shard(report.files[token]), targets.load_shard(inline.files[token])
    for k in targets.TARGET_KEYS:
      np.testing.assert_array_equal(a[k], b[k])


def test_missing_targets_folder_names_the_command(tmp_path):
  with pytest.raises(targets.TargetsError, match="python -m drivefuture_jax.scorer.targets"):
    targets.TargetStore(tmp_path)


def test_cli_writes_shards_beside_the_feature_caches(world_paths, tmp_path, capsys):
  from drivefuture_jax.scorer.vocab import save_vocabulary

  vocab = small_vocabulary(4, seed=5)
  path = save_vocabulary(vocab, tmp_path / "v.npz")
  args = ["--split", "synthetic_train", "--vocab", str(path), "--workers", "1", "--max-scenes", "1"]
  assert targets.main(args) == 0
  assert "1 built" in capsys.readouterr().out
  store = targets.TargetStore(targets.default_targets_dir(vocab, world_paths), vocab)
  assert len(store) == 1
  assert store.targets_dir.parent == world_paths.training_cache()
  assert targets.main(["--split", "synthetic_train", "--vocab", str(tmp_path / "no.npz")]) == 1
  assert "scorer.vocab" in capsys.readouterr().err
