"""Feature cache on a tiny synthetic world: round trip, resume, settings refusal, missing files."""

from __future__ import annotations

import dataclasses
import io
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from drivefuture_jax.data import cache as C
from drivefuture_jax.data import features as F
from drivefuture_jax.data import maps, stats
from drivefuture_jax.data.splits import resolve_split

from .conftest_features import TINY_SETTINGS, make_world, world_paths

SPLIT = "synthetic_train"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  return make_world(tmp_path_factory)


@pytest.fixture(scope="module")
def built(world, tmp_path_factory):
  """A cache of the train split built in-process, and its report."""
  cache_dir = tmp_path_factory.mktemp("cache")
  report = C.build_cache(
    SPLIT, TINY_SETTINGS, cache_dir, 0, paths=world_paths(world), progress=False
  )
  return cache_dir, report


def _split(world):
  return resolve_split(SPLIT, world_paths(world))


def _entries(cache_dir):
  """File name -> stored arrays of every entry."""
  return {p.name: C.load_entry(p) for p in sorted(cache_dir.glob("*/*.npz"))}


def assert_same_entries(dir_a, dir_b):
  a, b = _entries(dir_a), _entries(dir_b)
  assert sorted(a) == sorted(b)
  for name in a:
    assert sorted(a[name]) == sorted(b[name])
    for key in a[name]:
      np.testing.assert_array_equal(a[name][key], b[name][key], err_msg=f"{name} {key}")


def _jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
  buffer = io.BytesIO()
  Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
  return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))


def test_round_trip_equals_the_features(world, built):
  cache_dir, report = built
  loader = _split(world).scene_loader(world_paths(world))
  assert report.tokens == len(loader.tokens) == 7 and report.built == 7 and not report.skipped
  assert report.bytes_per_token > 0 and report.tokens_per_s > 0
  cache = C.FeatureCache(cache_dir, SPLIT, settings=TINY_SETTINGS)
  assert cache.tokens == loader.tokens
  for token in cache.tokens[:3]:
    scene = loader.get_scene(token)
    want = F.compute_features(
      scene, maps.get_map(scene.metadata.map_name, world / "maps"), TINY_SETTINGS
    )
    got = cache[token]
    assert got["token"] == token
    for key in (
      "status",
      "ego_motion",
      "trajectory",
      "has_trajectory",
      "has_future",
      "agent_states",
      "agent_labels",
    ):
      np.testing.assert_array_equal(got[key], want[key], err_msg=key)
      assert got[key].dtype == want[key].dtype, key
    np.testing.assert_array_equal(got["bev_labels"], want["bev_labels"])
    assert got["bev_labels"].dtype == np.int32
    assert got["images"].shape == (2, 2, 16, 64, 3) and got["images"].dtype == np.uint8
    for f in range(2):
      for v in range(2):
        np.testing.assert_array_equal(
          got["images"][f, v], _jpeg_round_trip(want["images"][f, v], 90)
        )
    np.testing.assert_array_equal(
      got["future_images"][1], _jpeg_round_trip(want["future_images"][1], 90)
    )


def test_raster_cache_is_exact_and_holds_no_images(world, tmp_path):
  """perception="bev_raster": the rasters come back bit for bit, no JPEG is stored."""
  settings = dataclasses.replace(
    TINY_SETTINGS, perception="bev_raster", raster_size=(24, 16), raster_pixel_size=2.0
  )
  assert settings.content_hash() != TINY_SETTINGS.content_hash()
  report = C.build_cache(SPLIT, settings, tmp_path, 0, paths=world_paths(world), progress=False)
  assert report.built == 7 and not report.skipped
  cache = C.FeatureCache(tmp_path, SPLIT, settings=settings)
  loader = _split(world).scene_loader(world_paths(world))
  for token in cache.tokens[:3]:
    stored = cache.load_encoded(token)
    assert "jpeg_data" not in stored and stored["raster"].dtype == np.uint8
    scene = loader.get_scene(token)
    want = F.compute_features(
      scene, maps.get_map(scene.metadata.map_name, world / "maps"), settings
    )
    got = cache[token]
    assert got["images"].shape == (1, 1, 24, 16, len(F.RASTER_CHANNELS))
    np.testing.assert_array_equal(got["images"], want["images"])
    np.testing.assert_array_equal(got["future_images"], want["future_images"])
    np.testing.assert_array_equal(got["bev_labels"], want["bev_labels"])
    assert got["images"].any()


def test_layout_manifest_and_atomic_files(built):
  cache_dir, report = built
  settings = json.loads((cache_dir / C.SETTINGS_FILE).read_text())
  assert settings["settings_hash"] == TINY_SETTINGS.content_hash() == report.settings_hash
  manifest = json.loads((cache_dir / C.MANIFEST_FILE).read_text())
  assert sorted(manifest["entries"]) == sorted(manifest["splits"][SPLIT]["tokens"])
  for token, log in manifest["entries"].items():
    assert (cache_dir / log / f"{token}.npz").is_file()
  assert not list(cache_dir.rglob("*.tmp-*"))
  with np.load(next(cache_dir.glob("*/*.npz")), allow_pickle=False) as npz:
    assert npz["jpeg_offsets"].shape == (7,) and npz["jpeg_data"].dtype == np.uint8
    assert npz["bev_labels"].dtype == np.uint8


def test_resume_after_an_interrupted_build(world, built, tmp_path, monkeypatch):
  full_dir, _ = built
  paths = world_paths(world)
  tokens = _split(world).scene_loader(paths).tokens
  real = C.compute_features
  calls = []

  def crash_on_fourth(scene, nuplan_map, settings):
    calls.append(scene.token)
    if len(calls) == 4:
      raise KeyboardInterrupt  # as if the build were stopped here
    return real(scene, nuplan_map, settings)

  monkeypatch.setattr(C, "compute_features", crash_on_fourth)
  with pytest.raises(KeyboardInterrupt):
    C.build_cache(SPLIT, TINY_SETTINGS, tmp_path, 0, paths=paths, progress=False)
  monkeypatch.setattr(C, "compute_features", real)
  assert len(list(tmp_path.glob("*/*.npz"))) == 3
  with pytest.raises(C.CacheError, match="no finished build"):
    C.FeatureCache(tmp_path, SPLIT)
  # A write cut short leaves only a temporary file, never a half entry.
  log_dir = next(p for p in tmp_path.iterdir() if p.is_dir())
  (log_dir / f".{tokens[5]}.npz.tmp-999").write_bytes(b"half an entry")
  report = C.build_cache(SPLIT, TINY_SETTINGS, tmp_path, 0, paths=paths, progress=False)
  assert (report.reused, report.built) == (3, 4)
  assert not list(tmp_path.rglob("*.tmp-*"))
  assert_same_entries(tmp_path, full_dir)
  assert C.FeatureCache(tmp_path, SPLIT).tokens == tokens
  again = C.build_cache(SPLIT, TINY_SETTINGS, tmp_path, 0, paths=paths, progress=False)
  assert (again.reused, again.built) == (7, 0)


def test_cache_of_other_settings_is_refused(world, built):
  cache_dir, _ = built
  other = dataclasses.replace(TINY_SETTINGS, image_size=(32, 128))
  with pytest.raises(C.CacheSettingsError, match=r"image_size: \[16, 64\] -> \[32, 128\]") as e:
    C.build_cache(SPLIT, other, cache_dir, 0, paths=world_paths(world), progress=False)
  assert str(cache_dir) in str(e.value) and "another folder" in str(e.value)
  with pytest.raises(C.CacheSettingsError, match="other feature settings"):
    C.FeatureCache(cache_dir, SPLIT, settings=other)
  with pytest.raises(C.CacheError, match="not a feature cache"):
    C.FeatureCache(cache_dir / "absent")


def test_missing_sensor_files_are_skipped_and_listed(world, tmp_path):
  root = tmp_path / "world"
  shutil.copytree(world / "openscene", root / "openscene")
  (root / "maps").symlink_to(world / "maps")
  paths = world_paths(root)
  loader = _split(root).scene_loader(paths)
  broken, no_future = loader.tokens[0], loader.tokens[3]
  scene = loader.get_scene(broken)
  missing = scene.sensor_root / scene.current_frame.cameras["CAM_L0"].data_path
  missing.unlink()
  scene = loader.get_scene(no_future)
  future = scene.frames[scene.metadata.num_history_frames - 1 + 3]
  (scene.sensor_root / future.cameras["CAM_B0"].data_path).unlink()
  report = C.build_cache(SPLIT, TINY_SETTINGS, tmp_path / "cache", 0, paths=paths, progress=False)
  # Windows overlap (stride 1): frame 3 is token 0's current frame and token 1's previous one;
  # token 3's future frame (9) is token 6's current frame.
  t = loader.tokens
  assert sorted(report.skipped) == sorted([broken, t[1], t[6]])
  assert str(missing) in report.skipped[broken] and str(missing) in report.skipped[t[1]]
  assert report.built == 4 and "3 skipped" in report.summary()
  cache = C.FeatureCache(tmp_path / "cache", SPLIT)
  assert broken not in cache and sorted(cache.skipped) == sorted(report.skipped)
  assert cache.tokens == [t[2], t[3], t[4], t[5]]
  with pytest.raises(KeyError, match="skipped"):
    cache.path(broken)
  got = cache[no_future]
  assert not bool(got["has_future"]) and not got["future_images"].any()


def test_worker_processes_write_the_same_entries(world, built, tmp_path):
  full_dir, _ = built
  report = C.build_cache(
    SPLIT, TINY_SETTINGS, tmp_path, 2, paths=world_paths(world), progress=False
  )
  assert report.built == 7
  assert_same_entries(tmp_path, full_dir)


def test_trajectory_stats_from_the_cache_equal_those_from_the_logs(world, built):
  # Training computes its normalisation from the feature cache (no images read); the logs give
  # the same numbers.
  cache = C.FeatureCache(built[0], SPLIT, settings=TINY_SETTINGS)
  from_cache = stats.resolve_stats("", cache)
  from_logs = stats.trajectory_stats(SPLIT, paths=world_paths(world))
  assert from_cache.split == SPLIT and from_cache.num_scenes == len(cache)
  np.testing.assert_allclose(from_cache.mean, from_logs.mean, rtol=1e-6)
  np.testing.assert_allclose(from_cache.std, from_logs.std, rtol=1e-6)
  assert stats.resolve_stats("navtrain", cache) == stats.NAVTRAIN_STATS
