"""One cache root for every command: JAX's compilation cache in ``xla/``, the default GP's fit."""

from pathlib import Path

import jax
import pytest
from jax.experimental.compilation_cache import compilation_cache as cc

from maic_jax import cache, cli
from maic_jax.senses import gp

_NAMES = (
    "jax_compilation_cache_dir",
    "jax_enable_compilation_cache",
    "jax_persistent_cache_min_compile_time_secs",
)


@pytest.fixture
def restore_jax_cache_config():
    before = {n: getattr(jax.config, n) for n in _NAMES}
    yield
    for n, v in before.items():
        jax.config.update(n, v)
    cc.reset_cache()


def test_one_root_for_compiled_programs_and_the_gp(monkeypatch, tmp_path):
    monkeypatch.setenv("MAIC_JAX_CACHE", str(tmp_path / "c"))
    assert cache.root() == tmp_path / "c"
    assert cache.compilation_dir() == tmp_path / "c" / "xla"
    assert gp.cache_dir() == cache.root()
    monkeypatch.delenv("MAIC_JAX_CACHE")
    assert cache.root() == Path("~/.cache/maic_jax").expanduser()


def test_cache_on_and_off(monkeypatch, tmp_path, restore_jax_cache_config):
    monkeypatch.setenv("MAIC_JAX_CACHE", str(tmp_path / "c"))
    monkeypatch.delenv("MAIC_JAX_NO_CACHE", raising=False)
    assert cache.enable_compilation_cache() == tmp_path / "c" / "xla"
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c" / "xla")
    assert jax.config.jax_persistent_cache_min_compile_time_secs <= 1.0
    assert cache.enable_compilation_cache(False) is None
    assert not jax.config.jax_enable_compilation_cache
    monkeypatch.setenv("MAIC_JAX_NO_CACHE", "1")
    assert cache.enable_compilation_cache() is None


def test_maic_commands_use_the_same_folder(monkeypatch, tmp_path, restore_jax_cache_config):
    # maic run / table / compare set JAX up through one helper; reproduce calls
    # enable_compilation_cache itself: both land in $MAIC_JAX_CACHE/xla, both obey NO_CACHE
    monkeypatch.setenv("MAIC_JAX_CACHE", str(tmp_path / "c"))
    monkeypatch.delenv("MAIC_JAX_NO_CACHE", raising=False)
    cli._setup_jax()
    assert jax.config.jax_enable_compilation_cache
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c" / "xla")
    monkeypatch.setenv("MAIC_JAX_NO_CACHE", "1")
    cli._setup_jax()
    assert not jax.config.jax_enable_compilation_cache
