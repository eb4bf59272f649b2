"""Plug insertion: layouts, the four macro-stage predicates on hand-built states, contact in the wrench, success."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from amc_jax.sim import scoring
from amc_jax.sim import vocab
from amc_jax.sim.env import SimEnv
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.plug import CLEARANCE
from amc_jax.sim.tasks.plug import PEG_HALF
from amc_jax.sim.tasks.plug import PLUG_HALF
from amc_jax.sim.tasks.plug import PlugTask

TIP_LOCAL = np.array([0.0, 0.0, -(PLUG_HALF[2] + 2 * PEG_HALF[2])])


def test_layouts_hide_an_offset_larger_than_the_clearance():
    task = PlugTask()
    train = [task.sample_layout(np.random.default_rng(s), "train") for s in range(300)]
    ood = [task.sample_layout(np.random.default_rng(s), "ood") for s in range(300)]
    assert not any(PlugTask.is_ood_layout(lay) for lay in train)
    assert all(PlugTask.is_ood_layout(lay) for lay in ood)
    for lay in train + ood:
        off = np.asarray(lay.params["socket_offset"])
        assert 0.003 - 1e-9 <= np.linalg.norm(off) <= 0.005 + 1e-9
        # a descent at the nominal pose never fits: along some slot axis the offset exceeds the per-side clearance
        yaw = lay.params["socket_yaw"]
        axes = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
        assert np.abs(axes @ off).max() > CLEARANCE / 2
        assert Layout.from_json(lay.to_json()) == lay
    assert task.sample_layout(np.random.default_rng(3), "train") == train[3]


@pytest.fixture(scope="module")
def plug_env():
    env = SimEnv.make("plug", seed=1, split="train", render=False)
    yield env
    env.close()


def _place_plug_tip(env, tip, yaw):
    """Put the plug (free joint) so that its peg tip is at `tip` with the blade's long axis at `yaw`."""
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    j = env.model.body_jntadr[env.model.body(scoring.PLUG_BODY).id]
    a = env.model.jnt_qposadr[j]
    env.data.qpos[a : a + 3] = np.asarray(tip) - R @ TIP_LOCAL
    env.data.qpos[a + 3 : a + 7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    mujoco.mj_forward(env.model, env.data)


def test_stage_predicates_on_hand_built_states(plug_env):
    env = plug_env
    env.reset()
    m, d, lay = env.model, env.data, env.layout
    assert env.task.progress(env, lay) == 0.0
    slide = m.jnt_qposadr[m.joint(scoring.PLUG_DRAWER_JOINT).id]
    d.qpos[slide] = 0.5 * lay.params["drawer_open_threshold"]
    mujoco.mj_forward(m, d)
    assert env.task.progress(env, lay) == 0.0
    d.qpos[slide] = lay.params["drawer_open_threshold"] + 0.01
    mujoco.mj_forward(m, d)
    assert env.task.progress(env, lay) == 1.0
    # grasped: the housing between the right finger pads, lifted; the same height away from the pads is not
    pads = [d.geom_xpos[m.geom(f"right_pad{k}").id].copy() for k in (1, 2)]
    mid = 0.5 * (pads[0] + pads[1])
    _place_plug_tip(env, mid + TIP_LOCAL, 0.0)
    assert scoring.plug_grasped(m, d, lay) and env.task.progress(env, lay) == 2.0
    _place_plug_tip(env, mid + TIP_LOCAL + [0, 0.1, 0], 0.0)
    assert not scoring.plug_grasped(m, d, lay) and env.task.progress(env, lay) == 1.0
    # aligned: tip a little above the true hole, blade along the slot (either way round)
    hole = d.site_xpos[m.site(scoring.PLUG_HOLE_SITE).id].copy()
    yaw = lay.params["socket_yaw"]
    for flip in (0.0, math.pi):
        _place_plug_tip(env, hole + [0.002, -0.001, 0.01], yaw + flip)
        assert scoring.plug_aligned(m, d, lay) and env.task.progress(env, lay) == 3.0
    _place_plug_tip(env, hole + [0.0, 0.0, 0.01], yaw + math.pi / 2)  # blade across the slot
    assert not scoring.plug_aligned(m, d, lay)
    _place_plug_tip(env, hole + [0.012, 0.0, 0.01], yaw)  # beside the hole
    assert not scoring.plug_aligned(m, d, lay)
    _place_plug_tip(env, hole + [0.0, 0.0, 0.05], yaw)  # too high
    assert not scoring.plug_aligned(m, d, lay)
    # inserted: tip below the rim inside the hole; on the rim at the nominal (offset) pose it is not
    _place_plug_tip(env, hole - [0, 0, 0.012], yaw)
    assert scoring.plug_inserted(m, d, lay) and env.task.progress(env, lay) == 4.0
    _place_plug_tip(env, hole - [0, 0, 0.004], yaw)
    assert not scoring.plug_inserted(m, d, lay)
    nominal = np.array([*lay.params["socket_nominal"], hole[2]])
    _place_plug_tip(env, nominal + [0, 0, 0.0005], yaw)
    assert not scoring.plug_inserted(m, d, lay)


def _run(env):
    texts, forces = [], []
    for text, a in env.task.expert(env, env.layout, env.rng_expert):
        obs = env.step_action(a, render=False)
        texts.append(text)
        forces.append(obs["wrench"][:, 0, :3])  # right arm, 4 samples at 120 Hz
    return texts, np.array(forces)


def test_insertion_contact_shows_in_the_wrench():
    env = SimEnv.make("plug", seed=0, split="train", render=False)
    texts, forces = _run(env)
    assert env.task.progress(env, env.layout) == 4.0
    segs = [t for i, t in enumerate(texts) if i == 0 or texts[i - 1] != t]
    assert segs == list(vocab.PLUG_SUBTASKS)
    texts = np.array(texts)
    align = forces[texts == vocab.PLUG_SUBTASKS[3]].reshape(-1, 3)
    insert = forces[texts == vocab.PLUG_SUBTASKS[4]].reshape(-1, 3)
    base = np.median(align[-16:], axis=0)  # the plug hanging still above the socket
    free = np.linalg.norm(align - base, axis=1).max()  # whole align segment: free motion incl. accelerations
    contact = np.linalg.norm(insert - base, axis=1).max()
    assert contact > 3.0 * free and contact > 5.0, (contact, free)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("split,seeds", [("train", range(1, 9)), ("ood", range(60, 63))])
def test_expert_inserts_the_plug(split, seeds, run_checked_expert):
    full = sum(run_checked_expert("plug", seed, split) == 4.0 for seed in seeds)
    assert full >= 0.9 * len(seeds), f"{full}/{len(seeds)} {split} plug episodes reached all four stages"


def test_expert_is_deterministic_in_the_seed():
    runs = []
    for _ in range(2):
        env = SimEnv.make("plug", seed=5, split="train", render=False)
        acts = []
        for _text, a in env.task.expert(env, env.layout, env.rng_expert):
            env.step_action(a, render=False)
            acts.append(a)
        runs.append(np.array(acts))
        env.close()
    assert runs[0].shape == runs[1].shape and np.array_equal(runs[0], runs[1])
