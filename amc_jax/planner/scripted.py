"""Scripted planner backend for the built-in simulation: the next subtask follows from the task state.

Task-state readers (`TaskStateReader`) read a `SimEnv` through its public API only (`env.model`, `env.data`,
`env.layout.params`, `env.body_pose`, `env.state16`) plus the physics predicates of `amc_jax.sim.scoring`, and
return `Evidence` (events that are true now + object state). `ScriptedPlanner` maps (memory M_{j-1}, evidence of
O_j) to the subtask the expert of `amc_jax.sim.tasks` would be executing, in the order the experts record them:

    plug: open the drawer -> pick up the plug -> reorient -> align -> insert
    vase: stabilize -> wipe (facing half) -> rotate (half-turn) -> wipe (other half) -> rotate -> return
    fruit: per fruit in the layout's order, pick (with the fruit's arm) -> place (in its box)

Events that cannot be undone in these tasks (drawer opened, vase stabilized, plug aligned) are taken from memory
once latched; states that can regress (plug held, fruit held / in its box, half-turns, clean halves) are read
from the current evidence, so a dropped plug sends the planner back to "pick up the plug".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from amc_jax.conventions import StateLayout
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.core import Planner
from amc_jax.planner.core import PlannerState
from amc_jax.sim import scoring
from amc_jax.sim import vocab

# Event names (they appear in the prompt and in memory, so they read as plain English).
LAYOUT = StateLayout.builtin()  # the simulator's robot: where the grippers sit in env.state16()
DRAWER_OPENED = "drawer opened"
PLUG_GRASPED = "plug grasped"
PLUG_IN_HAND = "plug in the right hand"
PLUG_REORIENTED = "plug reoriented"
PLUG_ALIGNED = "plug aligned"
PLUG_INSERTED = "plug inserted"
VASE_HELD = "vase held by the left arm"
VASE_RETURNED = "vase returned"


def vase_half_wiped(half: int) -> str:
    return f"vase half {half + 1} wiped"


def fruit_held(fruit: str) -> str:
    return f"{fruit} held"


def fruit_boxed(fruit: str) -> str:
    return f"{fruit} in its box"


# ---------------------------------------------------------------------------------------------------------
# Small physics readers on the env's public API


def _arm_bodies(model, arm: str) -> set[int]:
    return {
        b
        for b in range(model.nbody)
        if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(f"{arm}_")
    }


def _subtree(model, name: str) -> set[int]:
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if root < 0:
        raise KeyError(f"the scene has no body named {name!r}: is the env built for this task family?")
    out = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in out:
            out.add(b)
    return out


def _touching(env, a: set[int], b: set[int]) -> bool:
    m, d = env.model, env.data
    for c in d.contact[: d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if (b1 in a and b2 in b) or (b1 in b and b2 in a):
            return True
    return False


def _yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def _check_family(env, family: str) -> None:
    got = getattr(getattr(env, "layout", None), "family", None)
    if got != family:
        raise ValueError(f"{family} task-state reader got an env of family {got!r}")


class PlugReader:
    """Plug evidence: drawer opened, plug grasped (lifted in the right hand, `scoring.plug_grasped`), in the right
    hand (touching a right-arm body with the right gripper below half open, at any height: the lift test fails
    once the plug descends onto the socket), reoriented (blade yaw on the slot's, mod a half-turn, within the
    layout's align_yaw_tol_deg), aligned and inserted (`amc_jax.sim.scoring`)."""

    family = "plug"
    HELD_GRIPPER_BELOW = 0.5

    def read(self, env: Any) -> Evidence:
        _check_family(env, self.family)
        m, d, lay = env.model, env.data, env.layout
        p = lay.params
        grasped = scoring.plug_grasped(m, d, lay)
        inserted = scoring.plug_inserted(m, d, lay)
        _, R_plug = env.body_pose(scoring.PLUG_BODY)
        dyaw = (_yaw(R_plug) - float(p["socket_yaw"]) + math.pi / 2) % math.pi - math.pi / 2
        reoriented = abs(dyaw) <= math.radians(float(p["align_yaw_tol_deg"]))
        opened = scoring.drawer_opened(m, d, lay)
        g_right = float(LAYOUT.gripper(env.state16(), "right"))
        in_hand = g_right < self.HELD_GRIPPER_BELOW and _touching(
            env, _subtree(m, scoring.PLUG_BODY), _arm_bodies(m, "right")
        )
        events = {
            DRAWER_OPENED: opened,
            PLUG_GRASPED: grasped,
            PLUG_IN_HAND: bool(in_hand or grasped),
            PLUG_REORIENTED: bool((in_hand or grasped) and reoriented),
            PLUG_ALIGNED: scoring.plug_aligned(m, d, lay),
            PLUG_INSERTED: inserted,
        }
        plug = "in the socket" if inserted else ("held" if in_hand or grasped else "free")
        return Evidence(events=events, objects={"drawer": "open" if opened else "closed", "plug": plug})


class VaseReader:
    """Vase evidence: held by the left arm (in contact with a left-arm body, left gripper below half open),
    half-turns of the turntable, which halves are wiped, and whether the vase was returned."""

    family = "vase"
    HELD_GRIPPER_BELOW = 0.5

    def read(self, env: Any) -> Evidence:
        _check_family(env, self.family)
        m, d, lay = env.model, env.data, env.layout
        g_left = float(LAYOUT.gripper(env.state16(), "left"))
        held = g_left < self.HELD_GRIPPER_BELOW and _touching(
            env, _subtree(m, scoring.VASE_BODY), _arm_bodies(m, "left")
        )
        turns = int(scoring.vase_half_turns(m, d, lay))
        events = {VASE_HELD: bool(held), VASE_RETURNED: scoring.vase_returned(m, d, lay)}
        for half in (0, 1):
            events[vase_half_wiped(half)] = scoring.vase_half_clean(m, d, lay, half)
        return Evidence(events=events, objects={"vase half-turns": turns, "facing half": turns % 2 + 1})


class FruitReader:
    """Fruit evidence per fruit: resting in its box (`scoring.fruit_in_box`), held (touching its arm and lifted
    2 cm above its rest height); object state: the sorting order, each fruit's arm and box (from the layout)."""

    family = "fruit"
    LIFT = 0.02

    def read(self, env: Any) -> Evidence:
        _check_family(env, self.family)
        m, d, lay = env.model, env.data, env.layout
        events: dict[str, bool] = {}
        objects: dict[str, Any] = {"order": ", ".join(f["name"] for f in lay.params["fruits"])}
        for f in lay.params["fruits"]:
            name, arm = f["name"], f["arm"]
            pos, _ = env.body_pose(scoring.fruit_body(name))
            lifted = pos[2] > float(f["pos"][2]) + self.LIFT
            touching = _touching(env, _subtree(m, scoring.fruit_body(name)), _arm_bodies(m, arm))
            events[fruit_held(name)] = bool(lifted and touching)
            events[fruit_boxed(name)] = scoring.fruit_in_box(m, d, lay, name)
            objects[f"{name} arm"] = arm
            objects[f"{name} box"] = f["box"]
        return Evidence(events=events, objects=objects)


READERS = {"plug": PlugReader, "vase": VaseReader, "fruit": FruitReader}


def make_reader(family: str):
    if family not in READERS:
        raise KeyError(f"no task-state reader for family {family!r}; known: {sorted(READERS)}")
    return READERS[family]()


# ---------------------------------------------------------------------------------------------------------
# The scripted rules


def _need(evidence: Evidence, key: str, family: str) -> bool:
    if key not in evidence.events:
        raise KeyError(f"{family} scripted planner needs evidence event {key!r}; got {sorted(evidence.events)}")
    return evidence.events[key]


def _seen(memory: Memory, evidence: Evidence, key: str, family: str) -> bool:
    return _need(evidence, key, family) or memory.has(key)


def plug_next(memory: Memory, evidence: Evidence) -> str:
    s_open, s_pick, s_reorient, s_align, s_insert = vocab.PLUG_SUBTASKS
    if _need(evidence, PLUG_INSERTED, "plug"):
        return s_insert
    if not _seen(memory, evidence, DRAWER_OPENED, "plug"):
        return s_open
    if not _need(evidence, PLUG_IN_HAND, "plug"):
        return s_pick
    if memory.has(PLUG_ALIGNED) or _need(evidence, PLUG_ALIGNED, "plug"):
        return s_insert  # the descent and search leave the alignment window; stay in insert once aligned
    if not _need(evidence, PLUG_REORIENTED, "plug"):
        return s_reorient
    return s_align


def vase_next(memory: Memory, evidence: Evidence) -> str:
    s_stab, s_rot, s_wipe, s_ret = vocab.VASE_SUBTASKS
    if _seen(memory, evidence, VASE_RETURNED, "vase"):
        return s_ret
    turns = evidence.objects.get("vase half-turns")
    if not isinstance(turns, int) or isinstance(turns, bool):
        raise KeyError(f"vase scripted planner needs integer object state 'vase half-turns'; got {turns!r}")
    if turns >= 2:
        return s_ret
    if not _seen(memory, evidence, VASE_HELD, "vase"):
        return s_stab
    facing = turns % 2  # half 0 faces the wiping arm at the start, half 1 after one half-turn
    if not _need(evidence, vase_half_wiped(facing), "vase"):
        return s_wipe
    return s_rot


def fruit_next(memory: Memory, evidence: Evidence, prev: str | None) -> str:
    order = evidence.objects.get("order")
    if not isinstance(order, str) or not order:
        raise KeyError(f"fruit scripted planner needs object state 'order'; got {order!r}")
    for name in (s.strip() for s in order.split(",")):
        arm, box = evidence.objects.get(f"{name} arm"), evidence.objects.get(f"{name} box")
        if arm is None or box is None:
            raise KeyError(f"fruit scripted planner needs '{name} arm' and '{name} box' in the object state")
        if _need(evidence, fruit_boxed(name), "fruit"):
            continue
        if _need(evidence, fruit_held(name), "fruit"):
            return vocab.fruit_place(name, box)
        return vocab.fruit_pick(name, arm)
    return prev if prev is not None else vocab.fruit_place(name, box)  # all sorted: keep the last subtask


class ScriptedPlanner:
    """Backend for closed-loop evaluation in the simulation: the rules above on (M_{j-1}, evidence of O_j)."""

    def __init__(self, family: str):
        if family not in READERS:
            raise KeyError(f"no scripted planner for family {family!r}; known: {sorted(READERS)}")
        self.family = family

    def propose(self, prompt: str, vocabulary: Sequence[str], state: PlannerState, evidence: Evidence) -> str:
        if not evidence.events:
            raise ValueError("the scripted planner needs Evidence from a task-state reader, got none (text only?)")
        if self.family == "plug":
            return plug_next(state.memory, evidence)
        if self.family == "vase":
            return vase_next(state.memory, evidence)
        return fruit_next(state.memory, evidence, state.prev_subtask)


def scripted_planner(env: Any, **kwargs):
    """A `Planner` with the scripted backend and the family's reader for a SimEnv (task text from the env)."""
    family = env.layout.family
    return Planner(
        family, env.task.task_text(env.layout), ScriptedPlanner(family), reader=make_reader(family), **kwargs
    )
