"""The persistent compilation cache the `mwm` command turns on, and the compile-time counter."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import pytest

from mwmjax import compilation
from mwmjax.cli import main


@pytest.fixture
def cache_config(monkeypatch, tmp_path):
    """A clean JAX cache setting and MWM_HOME in tmp_path; restores JAX's setting afterwards."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("MWM_HOME", str(tmp_path))
    monkeypatch.delenv("MWM_COMPILE_CACHE", raising=False)
    yield tmp_path
    jax.config.update("jax_compilation_cache_dir", before)


def test_cli_puts_the_cache_under_mwm_home(cache_config, capsys):
    assert main(["version"]) == 0
    assert jax.config.jax_compilation_cache_dir == str(cache_config / "jax")
    assert (cache_config / "jax").is_dir()


def test_flag_turns_the_cache_off(cache_config, capsys):
    assert main(["--no-compile-cache", "version"]) == 0
    assert jax.config.jax_compilation_cache_dir is None
    assert not (cache_config / "jax").exists()


@pytest.mark.parametrize("value", ["0", "off", "False"])
def test_env_turns_the_cache_off(cache_config, monkeypatch, capsys, value):
    monkeypatch.setenv("MWM_COMPILE_CACHE", value)
    assert main(["version"]) == 0
    assert jax.config.jax_compilation_cache_dir is None


def test_a_directory_the_user_chose_is_kept(cache_config, capsys):
    mine = cache_config / "mine"
    jax.config.update("jax_compilation_cache_dir", str(mine))
    assert main(["version"]) == 0
    assert jax.config.jax_compilation_cache_dir == str(mine)
    assert not (cache_config / "jax").exists()


def test_compiled_programs_land_in_the_cache_and_are_loaded_back(tmp_path):
    """In fresh processes (JAX decides once per process whether a cache is in use): the first
    writes entries and finds none, the second loads them back."""
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp
        from mwmjax import compilation
        from mwmjax.cli import setup_compile_cache
        print(setup_compile_cache())
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        hits = []
        jax.monitoring.register_event_listener(lambda e, **k: hits.append(e) if e.endswith("cache_hits") else None)
        jax.jit(lambda x: jnp.sin(x) @ x.T + 3)(jnp.ones((4, 4))).block_until_ready()
        print(len(hits))
    """)
    env = {**os.environ, "MWM_HOME": str(tmp_path), "MWM_COMPILE_CACHE": "1", "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    (d1, hits1), (_, hits2) = (r.stdout.split() for r in runs)
    assert d1 == str(tmp_path / "jax") and any((tmp_path / "jax").iterdir())
    assert hits1 == "0" and int(hits2) >= 1  # jnp.ones and the jitted function, at least


def test_compile_timer_counts_compiles_only():
    f = jax.jit(lambda x: jnp.tanh(x) * 2.5 - x)
    x = jnp.ones((3, 5))
    with compilation.CompileTimer() as first:
        f(x).block_until_ready()
    with compilation.CompileTimer() as again:
        f(x).block_until_ready()
    assert first.count == 1 and first.seconds > 0
    assert again.count == 0 and again.seconds == 0.0
