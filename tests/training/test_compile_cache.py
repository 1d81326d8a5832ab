"""The persistent compilation cache: the folder named by the argument or the variable."""

import jax

from drivefuture_jax.training.compile_cache import enable_compilation_cache


def test_the_argument_then_the_environment_variable_name_the_folder(tmp_path, monkeypatch):
  before = jax.config.jax_compilation_cache_dir
  min_time = jax.config.jax_persistent_cache_min_compile_time_secs
  try:
    assert enable_compilation_cache(tmp_path / "a") == tmp_path / "a"
    assert (tmp_path / "a").is_dir() and jax.config.jax_compilation_cache_dir == str(tmp_path / "a")
    monkeypatch.setenv("DRIVEFUTURE_JAX_CACHE", str(tmp_path / "b"))
    assert enable_compilation_cache() == tmp_path / "b"
  finally:
    jax.config.update("jax_compilation_cache_dir", before)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
