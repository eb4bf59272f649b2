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


def _run_checked_expert(family: str, seed: int, split: str) -> float:
    """Run one scripted-expert episode without rendering; check its actions; return the physics-scored progress."""
    import numpy as np

    from amc_jax.sim import scene as sc
    from amc_jax.sim.env import SimEnv

    env = SimEnv.make(family, seed=seed, split=split, render=False)
    try:
        actions = []
        for _text, a in env.task.expert(env, env.layout, env.rng_expert):
            env.step_action(a, render=False)
            actions.append(a)
        actions = np.array(actions)
        assert len(actions) < env.task.max_steps, "the expert finishes within the episode budget"
        assert np.isfinite(actions).all()
        for arm, (q, g) in sc.split_state16(actions).items():
            lo, hi = env.info.arms[arm].joint_range.T
            assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all(), "expert targets respect the joint limits"
            assert (g >= 0).all() and (g <= 1).all()
        return env.task.progress(env, env.layout)
    finally:
        env.close()


@pytest.fixture
def run_checked_expert():
    """`run_checked_expert(family, seed, split) -> progress`, shared by the per-family expert sweeps."""
    return _run_checked_expert
