"""The persistent compilation cache every entry point turns on (`amc_jax._env.enable_compilation_cache`, issue 28).

The directory logic is checked in-process; turning the cache on is checked in a fresh interpreter (a process's
cache is initialized at its first compile, and this test process keeps it off, as tests/conftest.py sets), where a
second process finds the first one's entries.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from amc_jax import _env

REPO = Path(__file__).resolve().parents[1]


def test_cache_dir_from_the_environment(monkeypatch, tmp_path):
    assert os.environ[_env.CACHE_ENV] == "off"  # tests/conftest.py: nothing written to the user's home
    assert _env.enable_compilation_cache() is None
    for off in ("off", "0", "none", "", " OFF "):
        monkeypatch.setenv(_env.CACHE_ENV, off)
        assert _env.compilation_cache_dir() is None, off
    monkeypatch.setenv(_env.CACHE_ENV, str(tmp_path / "c"))
    assert _env.compilation_cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv(_env.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _env.compilation_cache_dir() == str(tmp_path / "xdg" / "amc_jax" / "xla")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert _env.compilation_cache_dir() == str(tmp_path / "home" / ".cache" / "amc_jax" / "xla")


PROBE = """
import amc_jax._env as e, jax, jax.numpy as jnp
path = e.enable_compilation_cache()
print(path, jax.config.jax_persistent_cache_min_compile_time_secs, jax.config.jax_persistent_cache_min_entry_size_bytes)
jax.jit(lambda x: jnp.sin(x) * 2 + 1)(jnp.ones(3)).block_until_ready()
"""


def _probe(env: dict) -> str:
    r = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_entry_point_cache_is_written_and_reused(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update({_env.CACHE_ENV: str(tmp_path / "xla"), "JAX_PLATFORMS": "cpu"})
    assert _probe(env) == f"{tmp_path / 'xla'} 0.0 0"
    entries = sorted(p.name for p in (tmp_path / "xla").iterdir())
    assert entries, "no compiled program was written"
    _probe(env)  # the same program again: a cache hit, nothing new written
    assert sorted(p.name for p in (tmp_path / "xla").iterdir()) == entries
    env[_env.CACHE_ENV] = "off"
    assert _probe(env).startswith("None ")
