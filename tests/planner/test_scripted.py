"""Scripted backend: subtask order from fake-env event sequences; the sim readers against direct physics edits;
one recorded plug expert episode driven through the closed-loop hook."""

from __future__ import annotations

import itertools
import math

import mujoco
import pytest

from amc_jax.planner import core
from amc_jax.planner import scripted as sp
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Planner
from amc_jax.sim import scoring
from amc_jax.sim import vocab


class FakeEnv:
    """Holds the current events / object state; a test advances it through a scripted sequence."""

    def __init__(self):
        self.events, self.objects = {}, {}


class FakeReader:
    def read(self, env):
        return Evidence(dict(env.events), dict(env.objects))


def run_sequence(family, steps, task=None):
    env = FakeEnv()
    planner = Planner(family, task or vocab.TASK_TEXT[family], sp.ScriptedPlanner(family), reader=FakeReader())
    outs = []
    for ev, obj in steps:
        env.events.update(ev)
        env.objects.update(obj)
        outs.append(planner.tick(env).subtask)
    return outs, planner


def collapse(xs):
    return [k for k, _ in itertools.groupby(xs)]


PLUG_KEYS = (sp.DRAWER_OPENED, sp.PLUG_GRASPED, sp.PLUG_REORIENTED, sp.PLUG_ALIGNED, sp.PLUG_INSERTED)


def plug_ev(**on):
    ev = {k: bool(on.get(k.replace(" ", "_"), False)) for k in PLUG_KEYS}
    ev[sp.PLUG_IN_HAND] = ev[sp.PLUG_GRASPED] or bool(on.get("in_hand", False))
    return ev


def test_plug_order_from_events():
    steps = [
        (plug_ev(), {}),
        (plug_ev(), {}),
        (plug_ev(drawer_opened=True), {}),
        (plug_ev(), {}),  # the drawer slid back a bit: "opened" stays latched in memory
        (plug_ev(plug_grasped=True), {}),
        (plug_ev(plug_grasped=True), {}),
        (plug_ev(plug_grasped=True, plug_reoriented=True), {}),
        (plug_ev(plug_grasped=True, plug_reoriented=True, plug_aligned=True), {}),
        (plug_ev(in_hand=True, plug_reoriented=True), {}),  # search leaves the window: stay in insert
        (plug_ev(plug_inserted=True), {}),
        (plug_ev(plug_inserted=True), {}),
    ]
    outs, planner = run_sequence("plug", steps)
    assert collapse(outs) == list(vocab.PLUG_SUBTASKS)
    assert outs[3] == "pick up the plug"
    assert [e for e in planner.state.memory.events if e.startswith("done: ")] == [
        core.done_event(s) for s in vocab.PLUG_SUBTASKS[:-1]
    ]


def test_plug_dropped_plug_goes_back_to_pick():
    outs, _ = run_sequence(
        "plug", [(plug_ev(drawer_opened=True), {}), (plug_ev(plug_grasped=True), {}), (plug_ev(), {})]
    )
    assert outs == ["pick up the plug", "reorient the plug", "pick up the plug"]


def vase_ev(held=False, w0=False, w1=False, returned=False):
    return {sp.VASE_HELD: held, sp.vase_half_wiped(0): w0, sp.vase_half_wiped(1): w1, sp.VASE_RETURNED: returned}


def vase_obj(turns):
    return {"vase half-turns": turns, "facing half": turns % 2 + 1}


def test_vase_order_from_events():
    steps = [
        (vase_ev(), vase_obj(0)),
        (vase_ev(held=True), vase_obj(0)),
        (vase_ev(held=True), vase_obj(0)),
        (vase_ev(held=True, w0=True), vase_obj(0)),
        (vase_ev(held=True, w0=True), vase_obj(0)),
        (vase_ev(held=True, w0=True), vase_obj(1)),
        (vase_ev(held=False, w0=True), vase_obj(1)),  # wiping does not need the grasp again (latched)
        (vase_ev(w0=True, w1=True), vase_obj(1)),  # released and regrasping during the second rotation
        (vase_ev(held=True, w0=True, w1=True), vase_obj(1)),
        (vase_ev(held=True, w0=True, w1=True), vase_obj(2)),
        (vase_ev(w0=True, w1=True, returned=True), vase_obj(2)),
    ]
    outs, planner = run_sequence("vase", steps)
    s_stab, s_rot, s_wipe, s_ret = vocab.VASE_SUBTASKS
    assert collapse(outs) == [s_stab, s_wipe, s_rot, s_wipe, s_rot, s_ret]
    assert planner.state.memory.count_done(s_rot) == 2 and planner.state.memory.count_done(s_wipe) == 2
    assert planner.state.memory.objects["vase half-turns"] == 2


def test_fruit_order_from_events():
    task = "sort the fruits into the boxes: the lime in the pink box, the apple in the blue box"
    objs = {"order": "lime, apple", "lime arm": "left", "lime box": "pink", "apple arm": "right", "apple box": "blue"}

    def ev(**kw):
        base = {sp.fruit_held(f): False for f in ("lime", "apple")} | {
            sp.fruit_boxed(f): False for f in ("lime", "apple")
        }
        return base | {k.replace("_", " "): v for k, v in kw.items()}

    steps = [
        (ev(), objs),
        (ev(lime_held=True), objs),
        (ev(), objs),  # the lime fell while being carried: pick it up again
        (ev(lime_held=True), objs),
        (ev(**{"lime in its box": True}), objs),
        (ev(**{"lime in its box": True, "apple held": True}), objs),
        (ev(**{"lime in its box": True, "apple in its box": True}), objs),
    ]
    outs, _ = run_sequence("fruit", steps, task)
    assert outs == [
        vocab.fruit_pick("lime", "left"), vocab.fruit_place("lime", "pink"), vocab.fruit_pick("lime", "left"),
        vocab.fruit_place("lime", "pink"), vocab.fruit_pick("apple", "right"), vocab.fruit_place("apple", "blue"),
        vocab.fruit_place("apple", "blue"),
    ]  # fmt: skip


def test_missing_evidence_is_a_clear_error_and_carries():
    with pytest.raises(KeyError, match="needs evidence event 'plug inserted'"):
        sp.plug_next(core.Memory(), Evidence({"drawer opened": True}))
    with pytest.raises(KeyError, match="vase half-turns"):
        sp.vase_next(core.Memory(), Evidence(vase_ev()))
    planner = Planner("plug", "g", sp.ScriptedPlanner("plug"))
    out = planner.tick("a text observation")  # the scripted backend needs Evidence: logged, carried
    assert out.source == "carried" and "needs Evidence" in planner.log[0].detail
    with pytest.raises(KeyError, match="no scripted planner"):
        sp.ScriptedPlanner("atomic")


# ---------------------------------------------------------------------------------------------------------
# Readers on the real simulation (physics edited directly, so the expected evidence is known)


def _set_joint(env, name, value):
    j = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, name)
    env.data.qpos[env.model.jnt_qposadr[j]] = value
    mujoco.mj_forward(env.model, env.data)


def test_plug_reader_on_sim():
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("plug", 3, render=False) as env:
        ev = sp.PlugReader().read(env)
        assert not any(ev.events.values()) and ev.objects == {"drawer": "closed", "plug": "free"}
        _set_joint(env, scoring.PLUG_DRAWER_JOINT, env.layout.params["drawer_open_threshold"] + 0.01)
        ev = sp.PlugReader().read(env)
        assert ev.events[sp.DRAWER_OPENED] and ev.objects["drawer"] == "open" and not ev.events[sp.PLUG_GRASPED]
        assert sp.plug_next(core.Memory(), ev) == "pick up the plug"
        with pytest.raises(ValueError, match="reader got an env of family 'plug'"):
            sp.VaseReader().read(env)


def test_vase_reader_on_sim():
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("vase", 1, render=False) as env:
        r = sp.VaseReader()
        ev = r.read(env)
        assert ev.objects == {"vase half-turns": 0, "facing half": 1} and not any(ev.events.values())
        _set_joint(env, scoring.vase_dirt_joint(0), env.layout.params["dirt_clean_travel"] + 0.005)
        _set_joint(env, scoring.VASE_HINGE, math.pi)
        ev = r.read(env)
        assert ev.events[sp.vase_half_wiped(0)] and not ev.events[sp.vase_half_wiped(1)]
        assert ev.objects == {"vase half-turns": 1, "facing half": 2}
        assert sp.vase_next(core.Memory((sp.VASE_HELD,)), ev) == "wipe the vase"
        _set_joint(env, scoring.VASE_HINGE, 2 * math.pi)
        assert r.read(env).events[sp.VASE_RETURNED]  # full turn, nothing touches it


@pytest.mark.slow
def test_hook_follows_the_plug_expert():
    """Drive the recorded plug expert; the 1 Hz hook's subtasks go through the vocabulary in order, and at each
    recorded boundary frame the planner (queried there from the loop's state) names the new subtask."""
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("plug", 0, render=False) as env:
        planner = sp.scripted_planner(env)
        src = core.planner_subtask_source(planner)
        labels, hooked, at_boundary = [], [], []
        for t, (sub, a) in enumerate(env.task.expert(env, env.layout, env.rng_expert)):
            if labels and sub != labels[-1]:
                st = core.PlannerState(planner.state.memory, labels[-1], planner.state.tick)
                at_boundary.append((sub, planner.query(env, st).subtask))
            hooked.append(src(env, None, t))
            labels.append(sub)
            env.step_action(a, render=False)
        assert env.task.success(env, env.layout)
    assert collapse(hooked) == list(vocab.PLUG_SUBTASKS)
    assert len(at_boundary) == 4 and all(want == got for want, got in at_boundary)
    assert planner.state.tick == math.ceil(len(labels) / core.PLANNER_PERIOD_STEPS)


def test_fruit_reader_on_sim():
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("fruit", 2, render=False) as env:
        r = sp.FruitReader()
        fruits = env.layout.params["fruits"]
        ev = r.read(env)
        assert not any(ev.events.values())
        assert ev.objects["order"] == ", ".join(f["name"] for f in fruits)
        first = fruits[0]
        assert sp.fruit_next(core.Memory(), ev, None) == vocab.fruit_pick(first["name"], first["arm"])
        # move the first fruit into its box (its slot, resting on the floor, at rest) by editing its free joint
        from amc_jax.sim.scene import TABLE_TOP_Z

        box = next(b for b in env.layout.params["boxes"] if b["color"] == first["box"])
        body = env.model.body(scoring.fruit_body(first["name"]))
        adr = env.model.jnt_qposadr[env.model.body_jntadr[body.id]]
        x, y = box["pos"][0] + first["slot"][0], box["pos"][1] + first["slot"][1]
        env.data.qpos[adr : adr + 3] = [x, y, TABLE_TOP_Z + env.layout.params["box_floor"] + first["rest_half_extent"]]
        env.data.qvel[:] = 0.0
        mujoco.mj_forward(env.model, env.data)
        ev = r.read(env)
        assert ev.events[sp.fruit_boxed(first["name"])], scoring.fruit_in_box(
            env.model, env.data, env.layout, first["name"]
        )
        second = fruits[1]
        assert sp.fruit_next(core.Memory(), ev, None) == vocab.fruit_pick(second["name"], second["arm"])
