"""Process environment for CPU entry points; import this before jax.

MJX on XLA:CPU needs `xla_cpu_use_fusion_emitters=false` (stack.md: FK 4.5 s -> 7 ms for 4096
configurations). The flag is harmless for the transformer, so CPU entry points always set it.
"""

import os


def configure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
    os.environ.setdefault("MUJOCO_GL", "egl")


configure_cpu_flags()
