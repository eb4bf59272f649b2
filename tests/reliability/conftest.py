"""Shared pieces of the reliability tests: subprocess environment, one-line-error checks, a tiny LeRobot dataset.

Subprocesses share one persistent XLA compilation cache (per test session), so each real training process compiles
its step once per session, not once per process.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
TOY = Path(__file__).with_name("_toy_train.py")


@pytest.fixture(scope="session")
def sub_env(tmp_path_factory) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["JAX_PLATFORMS"] = "cpu"
    # one CPU device, not the 8 fake ones of tests/conftest.py: an 8-way sharded tiny step compiles and runs at
    # twice the cost, and these processes test the loop, not the mesh
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("xla_cache"))
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    env.pop("AMC_DEBUG", None)
    return env


def run_py(args, env, timeout=300, **kw) -> subprocess.CompletedProcess:
    """`python ARGS` in the repository root, output captured as text."""
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout, **kw)  # fmt: skip


# Late write callbacks on a full disk: when one write of an orbax commit fails, orbax's asyncio loop closes while the
# commit's other writes are in flight, and as each finishes something calls `loop.call_soon_threadsafe` on the
# closed loop. The traceback has no Python frame above that call, so it is printed from native code (most likely
# tensorstore's completion thread), not through logging: `checkpoints._HeldLibraryErrors` cannot hold it back. Seen
# three times in one run on CI's machine (2026-12-25), never here: timing-dependent. Exactly that block is
# tolerated; any other traceback fails.
_LATE_TENSORSTORE_CALLBACK = re.compile(
    r"Traceback \(most recent call last\):\n"
    r'\s*File "[^"\n]*asyncio/base_events\.py", line \d+, in call_soon_threadsafe\n\s*self\._check_closed\(\)\n'
    r'\s*File "[^"\n]*asyncio/base_events\.py", line \d+, in _check_closed\n'
    r"\s*raise RuntimeError\('Event loop is closed'\)\n\s*RuntimeError: Event loop is closed\n?"
)


def error_line(stderr: str) -> str:
    """The command's one error line; fails on a traceback (other than the late write callbacks above) or on
    more than one error line."""
    stderr = _LATE_TENSORSTORE_CALLBACK.sub("", stderr)
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln for ln in stderr.splitlines() if ": error: " in ln or ln.startswith("error: ")]
    assert len(lines) == 1, stderr[-3000:]
    return lines[0]


def episode_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 16) states of the built-in robot inside its joint limits: [q_L(7), g_L, q_R(7), g_R]."""
    s = np.zeros((n, 16), np.float32)
    s[:, [3, 11]] = -1.5  # joint 4 lives in [-3.07, -0.07]
    s[:, [5, 13]] = 1.5  # joint 6 in [-0.02, 3.75]
    s[:, :] += rng.normal(0, 0.02, s.shape).astype(np.float32)
    s[:, [7, 15]] = rng.uniform(0.2, 0.8, (n, 2))
    return s


def write_tiny_dataset(root: Path, mutate=None, *, episodes: int = 3, frames: int = 40,
                       robot_type: str | None = "amc_dual_arm") -> Path:  # fmt: skip
    """A LeRobot v3.0 dataset without images: state, action (state layout, padded to 32), wrench, subtasks;
    `mutate(episode, frames_dict)` edits an episode's arrays before writing."""
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import write_dataset

    rng = np.random.default_rng(0)
    eps = []
    for e in range(episodes):
        s = episode_states(frames, rng)
        a = np.zeros((frames, 32), np.float32)
        a[:, :16] = s
        w = rng.normal(0, 2.0, (frames, 4, 2, 6)).astype(np.float32)
        fr = {"observation.state": s, "action": a, "observation.wrench": w}
        if mutate is not None:
            mutate(e, fr)
        eps.append(EpisodeData(frames=fr, task=f"task {e}", subtasks=[f"move the right arm up {e}"] * frames))
    return write_dataset(root, eps, fps=30, robot_type=robot_type)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A valid dataset with its norm stats (shared, read-only: copy it to break it)."""
    from amc_jax.data import compute_norm_stats
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.lerobot import LeRobotDataset

    root = write_tiny_dataset(tmp_path_factory.mktemp("data") / "tiny")
    compute_norm_stats(LeRobotDataset(root), action_horizon=8).save(root / STATS_FILENAME)
    return root
