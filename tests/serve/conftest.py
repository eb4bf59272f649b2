"""Serving fixtures: tiny checkpoints written as the trainer writes them (params + config / norm-stats / tokenizer
assets), and real server processes on loopback (`python -m amc_jax.serve --port 0`), started once per module."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SERVE_SETS = ("xla_opt_level=0", "num_steps=2", "host=127.0.0.1")


def write_checkpoint(root: Path, cfg, params, stats) -> Path:
    import jax.numpy as jnp
    import optax

    from amc_jax.config import config_to_dict
    from amc_jax.tokenizer import tokenizer_asset
    from amc_jax.training.checkpoints import Checkpointer
    from amc_jax.training.state import TrainState

    state = TrainState(step=jnp.int32(1), params=params, opt_state={"count": jnp.zeros((), jnp.int32)},
                       ema_params=None, tx=optax.identity())  # fmt: skip
    ck = Checkpointer(root / "checkpoints", async_save=False)
    ck.save(state, assets={"config": config_to_dict(cfg), "norm_stats": stats.to_json(),
                           "tokenizer": tokenizer_asset(cfg.data.tokenizer)})  # fmt: skip
    ck.wait()
    ck.close()
    return root


def _random_tiny_params(seed: int = 0) -> dict:
    """Every leaf of the tiny AMCPolicy random (no init compile; zero-init layers carry signal too)."""
    import jax

    from amc_jax.nn import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from tests.nn.conftest import random_params

    shapes = policy_param_shapes(model_from_config(get_variant("tiny")))
    return jax.tree.map(np.asarray, random_params(shapes, seed=seed))


def stats16():
    from amc_jax.data.norm import NormStats
    from tests.eval.conftest import _stats

    return NormStats({"state": _stats(16, -1.5, 1.5), "actions": _stats(16, -0.3, 0.3),
                      "wrench": _stats(6, -20.0, 20.0)})  # fmt: skip


@pytest.fixture(scope="session")
def amc_checkpoint(tmp_path_factory):
    """A zm-tiny checkpoint (route amc, force route on, 16-D state, the default camera map), random params."""
    from amc_jax.config import load_config

    cfg = load_config(str(REPO / "configs" / "zm.py:tiny"))
    return write_checkpoint(tmp_path_factory.mktemp("amc_ckpt"), cfg, _random_tiny_params(), stats16())


@pytest.fixture(scope="session")
def robot14_checkpoint(tmp_path_factory):
    """A 14-D robot (6 joints per arm) with its own camera names and no wrench in its data (no force input)."""
    from amc_jax.config import load_config
    from amc_jax.data.norm import NormStats
    from tests.eval.conftest import _stats

    cfg = load_config(str(REPO / "configs" / "zm.py:tiny"))
    cmap = (("base_0_rgb", "observation.images.top"), ("left_wrist_0_rgb", None),
            ("right_wrist_0_rgb", "observation.images.wrist"))  # fmt: skip
    cfg = dataclasses.replace(cfg, data=cfg.data.replace(camera_map=cmap, wrench_key=None, wrench_channels=20))
    stats = NormStats({"state": _stats(14, -1.5, 1.5), "actions": _stats(14, -0.3, 0.3)})
    return write_checkpoint(tmp_path_factory.mktemp("r14_ckpt"), cfg, _random_tiny_params(1), stats)


class Server:
    """A `python -m amc_jax.serve` process; `uri` once it prints its address."""

    def __init__(self, checkpoint: Path, *sets: str, backend: str = "jax", timeout: float = 240.0):
        cmd = [sys.executable, "-m", "amc_jax.serve", "--checkpoint", str(checkpoint), "--port", "0",
               "--backend", backend, *[a for s in (*SERVE_SETS, *sets) for a in ("--set", s)]]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)  # fmt: skip
        self.lines: list[str] = []
        found: queue.Queue = queue.Queue()

        def pump():
            for line in self.proc.stdout:
                self.lines.append(line)
                if "amc_jax.serve: serving" in line:
                    found.put(line.rsplit(" on ", 1)[1].strip())
            found.put(None)

        threading.Thread(target=pump, daemon=True).start()
        t0 = time.monotonic()
        try:
            uri = found.get(timeout=timeout)
        except queue.Empty:
            uri = None
        if uri is None:
            self.stop()
            raise RuntimeError(f"server did not start in {time.monotonic() - t0:.0f} s:\n" + "".join(self.lines[-40:]))
        self.uri = uri
        self.port = int(uri.rsplit(":", 1)[1])
        self.startup_s = time.monotonic() - t0

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@contextlib.contextmanager
def running_server(checkpoint, *sets, backend="jax"):
    s = Server(checkpoint, *sets, backend=backend)
    try:
        yield s
    finally:
        s.stop()


def sim_like_obs(rng: np.random.Generator, state_dim: int = 16, size: int = 24) -> dict:
    """A chunk request under the default camera map (random images, state inside the norm range)."""
    state = rng.uniform(-0.6, 0.6, state_dim).astype(np.float32)
    cams = ("observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist")
    return {"prompt": "move the right arm up", "observation.state": state,
            **{k: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for k in cams}}  # fmt: skip


class Stub:
    """Backend (host.Backend / runtime Backend) that records its inputs; z_M = a counter per encode, z = z_M + offset
    (to see what it was fed)."""

    name, route = "stub", "amc"

    def __init__(self, horizon=50, width=32):
        self.calls, self.h, self.a, self.n = [], horizon, width, 0

    def encode(self, batch, null_batch, force):
        self.n += 1
        self.calls.append(("encode", batch, force))
        return {"prefix": self.n}, np.full((1, 2, 4), float(self.n))

    def condition(self, prefix, z_m, force, offset):
        self.calls.append(("condition", z_m.copy(), force, offset))
        return prefix, z_m + offset

    def denoise(self, prefix, z, noise, rtc_prefix, offset):
        self.calls.append(("denoise", z.copy(), offset))
        x = noise + z.mean()
        x[:, :offset] = rtc_prefix[:, :offset]
        return x
