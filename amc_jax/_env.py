"""Process environment for CPU entry points; import this before jax.

MJX on XLA:CPU in jaxlib 0.10 needs `xla_cpu_use_fusion_emitters=false` (stack.md: FK 4.5 s -> 7 ms
for 4096 configurations). jaxlib 0.11 no longer knows the flag and aborts at start-up when it is
set ("Unknown flag in XLA_FLAGS", seen on the H100 machine), so it is added only for the jaxlib
versions that have it. The version is read from package metadata: importing jax here would freeze
XLA_FLAGS before we set them.
"""

from __future__ import annotations

import os
from importlib import metadata

_FLAG = "--xla_cpu_use_fusion_emitters=false"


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


configure_cpu_flags()
