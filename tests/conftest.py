"""Test setup: CPU only, 8 fake devices for sharding tests, and the MJX-on-CPU XLA flag.

These variables must be set before JAX is imported anywhere (stack.md: MJX on CPU needs
xla_cpu_use_fusion_emitters=false, or FK takes seconds instead of milliseconds).
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags += " --xla_force_host_platform_device_count=8"
os.environ["XLA_FLAGS"] = _flags.strip()

from amc_jax import _env  # noqa: E402,F401  (adds the MJX CPU flag where this jaxlib knows it)

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import pytest  # noqa: E402


def pytest_collection_modifyitems(config, items):
    try:
        import jax

        has_gpu = any(d.platform == "gpu" for d in jax.devices())
    except Exception:  # pragma: no cover - jax missing is a collection error elsewhere
        has_gpu = False
    skip_gpu = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)
