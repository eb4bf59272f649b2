"""Process environment for CPU entry points; import this before jax.

MJX on XLA:CPU in jaxlib 0.10 needs `xla_cpu_use_fusion_emitters=false` (stack.md: FK 4.5 s -> 7 ms
for 4096 configurations). jaxlib 0.11 no longer knows the flag and aborts at start-up when it is
set ("Unknown flag in XLA_FLAGS", seen on the H100 machine), so it is added only for the jaxlib
versions that have it. The version is read from package metadata: importing jax here would freeze
XLA_FLAGS before we set them.

`enable_compilation_cache()` (called by every entry point's `main`: train, eval, serve, quickstart) turns on JAX's
persistent compilation cache for every program, whatever its compile time or size (issue 28: a fresh process
compiles the same train step, teacher and sampler programs again). Directory: `$AMC_JAX_CACHE`, else
`$XDG_CACHE_HOME/amc_jax/xla` (`~/.cache/amc_jax/xla`); `AMC_JAX_CACHE=off` (or `0`, `none`, empty) turns it off,
and a directory already configured for JAX (`JAX_COMPILATION_CACHE_DIR`) is kept. The tests set it off.
"""

from __future__ import annotations

import os
from importlib import metadata

_FLAG = "--xla_cpu_use_fusion_emitters=false"
CACHE_ENV = "AMC_JAX_CACHE"  # the persistent compilation cache's directory, or off / 0 / none / "" to disable it
_CACHE_OFF = ("", "0", "off", "none", "false", "no")


def jaxlib_needs_fusion_flag() -> bool:
    """True for the jaxlib releases whose CPU fusion emitters make MJX scatters slow (0.10.x)."""
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return False
    major_minor = tuple(int(p) for p in version.split(".")[:2] if p.isdigit())
    return major_minor == (0, 10)


def configure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags and jaxlib_needs_fusion_flag():
        os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()
    os.environ.setdefault("MUJOCO_GL", "egl")


def compilation_cache_dir() -> str | None:
    """Where the persistent compilation cache lives (None: off), from `$AMC_JAX_CACHE` or the user cache."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in _CACHE_OFF else os.path.expanduser(value)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "amc_jax", "xla")


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for every program (minimum compile time 0 s, minimum entry size 0
    bytes); returns the directory in use, or None when it is off. Imports jax, so call it from `main`, after this
    module set the XLA flags. The config names exist in jax 0.10 and 0.11."""
    path = compilation_cache_dir()
    if path is None:
        return None
    import jax

    current = jax.config.jax_compilation_cache_dir
    path = current or path
    if not current:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
    for name, value in (("jax_persistent_cache_min_compile_time_secs", 0.0),
                        ("jax_persistent_cache_min_entry_size_bytes", 0)):  # fmt: skip
        try:
            jax.config.update(name, value)
        except AttributeError:  # a jax without the option: the cache still works, with that option's default
            pass
    return path


configure_cpu_flags()
