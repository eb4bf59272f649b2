"""Vase wiping: the five points on hand-built states, wiping only through contact, expert success."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from amc_jax.sim import scoring
from amc_jax.sim import vocab
from amc_jax.sim.env import SimEnv
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.vase import NECK_GRASP_Z
from amc_jax.sim.tasks.vase import VaseTask


def test_layouts_split_and_determinism():
    task = VaseTask()
    train = [task.sample_layout(np.random.default_rng(s), "train") for s in range(200)]
    ood = [task.sample_layout(np.random.default_rng(s), "ood") for s in range(200)]
    assert not any(VaseTask.is_ood_layout(lay) for lay in train)
    assert all(VaseTask.is_ood_layout(lay) for lay in ood)
    assert task.sample_layout(np.random.default_rng(5), "train") == train[5]
    assert all(Layout.from_json(lay.to_json()) == lay for lay in train[:20] + ood[:20])


@pytest.fixture(scope="module")
def vase_env():
    env = SimEnv.make("vase", seed=4, split="train", render=False)
    yield env
    env.close()


def _set(env, joint: str, value: float):
    env.data.qpos[env.model.jnt_qposadr[env.model.joint(joint).id]] = value
    mujoco.mj_forward(env.model, env.data)


def test_points_on_hand_built_states(vase_env):
    env = vase_env
    env.reset()
    m, d, lay = env.model, env.data, env.layout
    assert env.task.progress(env, lay) == 0.0
    _set(env, scoring.VASE_HINGE, math.pi)
    assert env.task.progress(env, lay) == 1.0
    _set(env, scoring.VASE_HINGE, -math.pi)  # turned the other way: no net half-turn
    assert env.task.progress(env, lay) == 0.0
    _set(env, scoring.VASE_HINGE, 2 * math.pi - math.radians(30))
    assert env.task.progress(env, lay) == 1.0 and not scoring.vase_returned(m, d, lay)
    _set(env, scoring.VASE_HINGE, 2 * math.pi)  # two half-turns, back at the start angle, untouched
    assert scoring.vase_returned(m, d, lay) and env.task.progress(env, lay) == 3.0
    clean = lay.params["dirt_clean_travel"]
    _set(env, scoring.vase_dirt_joint(0), 0.6 * clean)
    assert not scoring.vase_half_clean(m, d, lay, 0) and env.task.progress(env, lay) == 3.0
    _set(env, scoring.vase_dirt_joint(0), clean + 0.002)
    assert env.task.progress(env, lay) == 4.0
    _set(env, scoring.vase_dirt_joint(1), clean + 0.002)
    assert env.task.progress(env, lay) == 5.0
    # a gripper still on the neck: not returned
    vp, _ = env.body_pose(scoring.VASE_BODY)
    ids = env.info.arms["left"]
    q = env.ik.solve("left", np.array([vp[0], vp[1], vp[2] + NECK_GRASP_Z]), None, env.arm_q("left"))
    d.qpos[ids.qpos_adr] = q
    d.qpos[ids.finger_qpos_adr] = 0.0  # closed fingers inside the neck
    mujoco.mj_forward(m, d)
    assert not scoring.vase_returned(m, d, lay) and env.task.progress(env, lay) == 4.0
    with pytest.raises(ValueError, match="half must be 0 or 1"):
        scoring.vase_half_clean(m, d, lay, 2)


def _dirt_contact(env, half: int) -> bool:
    m, d = env.model, env.data
    g = m.geom(f"vase_dirt{half}_geom").id
    robot = scoring.robot_bodies(m)
    for c in d.contact[: d.ncon]:
        other = c.geom2 if c.geom1 == g else (c.geom1 if c.geom2 == g else -1)
        if other >= 0 and m.geom_bodyid[other] in robot:
            return True
    return False


def test_expert_wipes_through_contact_and_scores_five():
    env = SimEnv.make("vase", seed=0, split="train", render=False)
    m, d = env.model, env.data
    adr = [m.jnt_qposadr[m.joint(scoring.vase_dirt_joint(h)).id] for h in (0, 1)]
    moved_free, moved_contact, texts = np.zeros(2), np.zeros(2), []
    for text, a in env.task.expert(env, env.layout, env.rng_expert):
        before = d.qpos[adr].copy()
        env.step_action(a, render=False)
        delta = np.abs(d.qpos[adr] - before)
        for h in (0, 1):
            (moved_contact if _dirt_contact(env, h) else moved_free)[h] += delta[h]
        texts.append(text)
    assert env.task.progress(env, env.layout) == 5.0
    segs = [t for i, t in enumerate(texts) if i == 0 or texts[i - 1] != t]
    s_stab, s_rot, s_wipe, s_ret = vocab.VASE_SUBTASKS
    assert segs == [s_stab, s_wipe, s_rot, s_wipe, s_rot, s_ret]
    # the dirt moved (almost) only while a robot geom touched it: sustained frictional contact did the wiping
    assert (moved_contact > env.layout.params["dirt_clean_travel"]).all()
    assert (moved_free < 0.1 * moved_contact).all(), (moved_free, moved_contact)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("split,seeds", [("train", range(1, 7)), ("ood", range(50, 52))])
def test_expert_scores_full_vase_progress(split, seeds, run_checked_expert):
    full = sum(run_checked_expert("vase", seed, split) == 5.0 for seed in seeds)
    assert full >= 0.9 * len(seeds), f"{full}/{len(seeds)} {split} vase episodes scored 5 points"
