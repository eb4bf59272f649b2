"""Fruit sorting: layouts (train/ood disjoint), physics-only progress on hand-built states, expert success."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from amc_jax.sim import scene as sc
from amc_jax.sim import scoring
from amc_jax.sim import vocab
from amc_jax.sim.env import SimEnv
from amc_jax.sim.tasks import make_task
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.fruit import FRUIT_GEOMS
from amc_jax.sim.tasks.fruit import FruitTask


def _layouts(split: str, n: int):
    task = FruitTask()
    return [task.sample_layout(np.random.default_rng(s), split) for s in range(n)]


def test_make_task_finds_the_family():
    assert isinstance(make_task("fruit"), FruitTask)


def test_ood_layouts_never_occur_in_train():
    train, ood = _layouts("train", 400), _layouts("ood", 400)
    assert not any(FruitTask.is_ood_layout(lay) for lay in train)
    assert all(FruitTask.is_ood_layout(lay) for lay in ood)
    # both regions really differ (boxes and fruits), not only by a threshold artefact
    tb = min(b["pos"][0] for lay in train for b in lay.params["boxes"])
    ob = max(b["pos"][0] for lay in ood for b in lay.params["boxes"])
    tf = max(f["pos"][0] for lay in train for f in lay.params["fruits"])
    of = min(f["pos"][0] for lay in ood for f in lay.params["fruits"])
    assert tb - ob > 0.1 and of - tf > 0.05


def test_layout_invariants_and_json_roundtrip():
    for lay in _layouts("train", 60) + _layouts("ood", 60):
        p = lay.params
        names = [f["name"] for f in p["fruits"]]
        assert len(set(names)) == len(names) == FruitTask.max_points and set(names) <= set(vocab.FRUITS)
        colors = [b["color"] for b in p["boxes"]]
        assert 2 <= len(colors) <= 3 and len(set(colors)) == len(colors) and set(colors) <= set(vocab.BOX_COLORS)
        assert {f["arm"] for f in p["fruits"]} == {"right", "left"}  # both arms work
        for f in p["fruits"]:
            assert (f["pos"][1] < 0) == (f["arm"] == "right"), "a fruit is picked by the arm on its side"
            assert f["box"] in colors
        for c in colors:
            assert sum(f["box"] == c for f in p["fruits"]) <= 2
        xy = np.array([f["pos"][:2] for f in p["fruits"]])
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
        assert d.min() >= 0.11
        assert Layout.from_json(lay.to_json()) == Layout.from_json(json.dumps(json.loads(lay.to_json())))
    a, b = FruitTask().sample_layout(np.random.default_rng(7), "train"), _layouts("train", 8)[7]
    assert a == b  # deterministic in the seed


def test_task_text_and_subtasks_use_the_vocabulary():
    task = FruitTask()
    lay = _layouts("train", 1)[0]
    text = task.task_text(lay)
    assert text.startswith(vocab.TASK_TEXT["fruit"])
    for f in lay.params["fruits"]:
        assert f"the {f['name']} in the {f['box']} box" in text
    subs = task.subtasks(lay)
    assert len(subs) == 2 * len(lay.params["fruits"]) and set(subs) <= set(vocab.FRUIT_SUBTASKS)


@pytest.fixture(scope="module")
def fruit_env():
    env = SimEnv.make("fruit", seed=2, split="train", render=False)
    yield env
    env.close()


def _set_free(env, body: str, pos, quat=(1, 0, 0, 0), vel=(0, 0, 0)):
    j = env.model.body_jntadr[env.model.body(body).id]
    a, v = env.model.jnt_qposadr[j], env.model.jnt_dofadr[j]
    env.data.qpos[a : a + 3] = pos
    env.data.qpos[a + 3 : a + 7] = quat
    env.data.qvel[v : v + 6] = 0
    env.data.qvel[v : v + 3] = vel
    mujoco.mj_forward(env.model, env.data)


def test_progress_predicates_on_hand_built_states(fruit_env):
    env = fruit_env
    env.reset()
    lay = env.layout
    assert env.task.progress(env, lay) == 0.0  # everything starts on the table
    boxes = {b["color"]: b for b in lay.params["boxes"]}
    f = lay.params["fruits"][0]
    name, body = f["name"], scoring.fruit_body(f["name"])
    b = boxes[f["box"]]
    rest = sc.TABLE_TOP_Z + lay.params["box_floor"] + FRUIT_GEOMS[name][4]
    # resting on the floor of its own box: one point
    _set_free(env, body, [b["pos"][0], b["pos"][1], rest])
    assert scoring.fruit_in_box(env.model, env.data, lay, name)
    assert env.task.progress(env, lay) == 1.0
    # near the inner wall but inside: still in; just outside the wall: out
    hx = lay.params["box_inner_half"][0]
    _set_free(env, body, [b["pos"][0] + hx - 0.002, b["pos"][1], rest])
    assert scoring.fruit_in_box(env.model, env.data, lay, name)
    _set_free(env, body, [b["pos"][0] + hx + 0.02, b["pos"][1], rest])
    assert not scoring.fruit_in_box(env.model, env.data, lay, name)
    # above the box (held or falling) is not resting inside it
    _set_free(env, body, [b["pos"][0], b["pos"][1], rest + 0.08])
    assert not scoring.fruit_in_box(env.model, env.data, lay, name)
    # inside but moving fast (just dropped, rolling) is not resting
    _set_free(env, body, [b["pos"][0], b["pos"][1], rest], vel=(0.5, 0, 0))
    assert not scoring.fruit_in_box(env.model, env.data, lay, name)
    # in a box of the wrong colour: no point
    other = [c for c in boxes if c != f["box"]][0]
    _set_free(env, body, [boxes[other]["pos"][0], boxes[other]["pos"][1], rest])
    assert not scoring.fruit_in_box(env.model, env.data, lay, name)
    # all fruits in their boxes (slots apart): full points
    for g in lay.params["fruits"]:
        bb = boxes[g["box"]]
        r = sc.TABLE_TOP_Z + lay.params["box_floor"] + FRUIT_GEOMS[g["name"]][4]
        _set_free(env, scoring.fruit_body(g["name"]), [bb["pos"][0] + g["slot"][0], bb["pos"][1], r])
    assert env.task.progress(env, lay) == FruitTask.max_points
    with pytest.raises(KeyError, match="not in this layout"):
        scoring.fruit_in_box(env.model, env.data, lay, "durian")


def run_expert(env):
    """Run the scripted expert without rendering; return (subtask texts, actions)."""
    texts, actions = [], []
    for text, a in env.task.expert(env, env.layout, env.rng_expert):
        texts.append(text)
        actions.append(a)
        env.step_action(a, render=False)
    return texts, np.array(actions)


def check_actions(env, actions):
    assert actions.shape[1] == sc.STATE_DIM and np.isfinite(actions).all()
    for arm, (q, g) in sc.split_state16(actions).items():
        lo, hi = env.info.arms[arm].joint_range.T
        assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all(), "expert targets respect the joint limits"
        assert (g >= 0).all() and (g <= 1).all()


@pytest.mark.slow
@pytest.mark.parametrize("split,seeds", [("train", range(8)), ("ood", range(100, 104))])
def test_expert_sorts_all_fruits(split, seeds):
    full = 0
    for seed in seeds:
        env = SimEnv.make("fruit", seed=seed, split=split, render=False)
        texts, actions = run_expert(env)
        check_actions(env, actions)
        assert len(texts) <= env.task.max_steps
        # segments follow the layout: pick, place per fruit, in order, every text from the vocabulary
        segs = [t for i, t in enumerate(texts) if i == 0 or texts[i - 1] != t]
        assert segs == env.task.subtasks(env.layout)
        full += env.task.progress(env, env.layout) == env.task.max_points
        env.close()
    assert full >= 0.9 * len(seeds), f"{full}/{len(seeds)} {split} episodes sorted every fruit"
