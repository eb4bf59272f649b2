"""Shared fixtures for the simulation tests: small images, rendering only where a test needs pixels."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def atomic_env():
    from amc_jax.sim.env import SimEnv

    env = SimEnv.make("atomic", seed=3, split="train", image_size=(32, 40), render=False)
    yield env
    env.close()
