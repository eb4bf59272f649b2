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
# no persistent compilation cache in tests (entry points turn it on; it would write to the user's ~/.cache),
# also for the CLIs the tests start as subprocesses
os.environ[_env.CACHE_ENV] = "off"
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import pytest  # noqa: E402

# Files that take minutes on a 2-core CPU, heaviest first (`--durations`, 2026-12-17: imitation 570 s, the loss-falls
# fixture 360 s, multihost 350 s, baselines 320 s, process faults 290 s, teacher 210 s, codebook 170 s, backbone
# 150 s). Under `-n 2 --dist loadfile` xdist hands out whole files; by default it sorts them by test count, which
# starts these one-test files last and leaves one worker running them alone at the end. They go first instead (the
# longest-first rule), and every other file keeps its collection order.
HEAVY_FIRST = (
    "tests/eval/test_closed_loop_replay.py",
    "tests/eval/test_imitation.py",
    "tests/training/test_loss_falls.py",
    "tests/training/test_multihost.py",
    "tests/training/test_baselines.py",
    "tests/reliability/test_process_faults.py",
    "tests/training/test_teacher.py",
    "tests/test_own_robot_e2e.py",
    "tests/training/test_codebook_learning.py",
    "tests/nn/test_backbone.py",
    "tests/eval/test_baselines.py",
    "tests/test_train_e2e.py",
)


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: schedule files in the order collected below
        config.option.loadscopereorder = False


def _heavy_rank(item) -> int:
    path = item.nodeid.split("::", 1)[0]
    return HEAVY_FIRST.index(path) if path in HEAVY_FIRST else len(HEAVY_FIRST)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_heavy_rank)  # stable: files keep their tests' order, the rest their collection order
    try:
        import jax

        has_gpu = any(d.platform == "gpu" for d in jax.devices())
    except Exception:  # pragma: no cover - jax missing is a collection error elsewhere
        has_gpu = False
    skip_gpu = pytest.mark.skip(reason="needs a GPU")
    for item in items:
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)
