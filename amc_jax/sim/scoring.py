"""Task-progress scoring shared by the simulation environment and evaluation (paper Sec. Baselines and Metrics).

A trial that earns s points of a task's prespecified maximum S scores 100 * s / S. The per-family point
predicates below are pure functions of (model, data, layout): they read only the physics state (body poses,
joint positions, velocities, contacts) and the layout's geometry, never a script's bookkeeping. Every quantity
that must accumulate over an episode (turntable rotation, wiped dirt) is itself a physical state variable
(an unbounded hinge angle, a dirt patch on a friction-loaded slide joint), so no hidden counter is needed.

Names of the bodies / joints / sites the tasks create live here so the tasks and the predicates agree.

Frames: everything is in the world frame; the robot's `base` body sits at the world origin with identity
orientation, so world == robot base frame.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from amc_jax.sim import vocab

# ---------------------------------------------------------------------------------------------------------
# Names shared by the tasks (which create them) and the predicates (which read them).


def fruit_body(fruit: str) -> str:
    return f"fruit_{fruit}"


def box_body(color: str) -> str:
    return f"box_{color}"


PLUG_DRAWER_JOINT = "drawer_slide"
PLUG_BODY = "plug"
PLUG_TIP_SITE = "plug_tip"  # centre of the peg's lower face, in the plug body
PLUG_SOCKET_BODY = "socket"
PLUG_HOLE_SITE = "socket_hole"  # centre of the hole at rim height, axes = slot axes (x = long side)
VASE_BODY = "vase"
VASE_HINGE = "vase_hinge"


def vase_dirt_joint(half: int) -> str:
    return f"vase_dirt{half}_slide"


# ---------------------------------------------------------------------------------------------------------
# Normalisation.


def progress_percent(family: str, points: float, max_points: float) -> float:
    """Normalized task progress 100 * points / max_points (paper Sec. Baselines and Metrics)."""
    if family not in vocab.FAMILIES:
        raise ValueError(f"unknown task family {family!r}; known: {vocab.FAMILIES}")
    if not (max_points > 0 and math.isfinite(max_points)):
        raise ValueError(f"max_points must be a positive finite number, got {max_points!r}")
    if family in vocab.MAX_POINTS and max_points != vocab.MAX_POINTS[family]:
        raise ValueError(f"{family} progress has max_points {vocab.MAX_POINTS[family]}, got {max_points}")
    if not (0 <= points <= max_points + 1e-9):
        raise ValueError(f"points must lie in [0, {max_points}], got {points!r}")
    return 100.0 * float(points) / float(max_points)


# ---------------------------------------------------------------------------------------------------------
# Small physics readers.


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"the scene has no {kind.name[6:].lower()} named {name!r}: was it built for this task?")
    return i


def _body_pose(model, data, name: str) -> tuple[np.ndarray, np.ndarray]:
    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    return data.xpos[b].copy(), data.xmat[b].reshape(3, 3).copy()


def _joint_qpos(model, data, name: str) -> float:
    j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    return float(data.qpos[model.jnt_qposadr[j]])


def _free_body_speed(model, data, name: str) -> float:
    """Linear speed of a body on a free joint (m/s)."""
    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    j = model.body_jntadr[b]
    if j < 0 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {name!r} has no free joint")
    d = model.jnt_dofadr[j]
    return float(np.linalg.norm(data.qvel[d : d + 3]))


def _bodies_in_contact(model, data, body_a: set[int], body_b: set[int]) -> bool:
    for c in data.contact[: data.ncon]:
        b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
        if (b1 in body_a and b2 in body_b) or (b2 in body_a and b1 in body_b):
            return True
    return False


def _subtree(model, root: int) -> set[int]:
    out = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in out:
            out.add(b)
    return out


def robot_bodies(model: mujoco.MjModel) -> set[int]:
    """All bodies of the robot (the subtree under `base`)."""
    return _subtree(model, _id(model, mujoco.mjtObj.mjOBJ_BODY, "base"))


# ---------------------------------------------------------------------------------------------------------
# Fruit sorting: one point per fruit resting inside its assigned box.

FRUIT_REST_SPEED = 0.15  # m/s: a fruit faster than this is still moving (dropped, rolling), not resting


def fruit_in_box(model, data, layout, fruit: str) -> bool:
    """True when `fruit` rests inside its assigned box: centre within the inner walls, low near the floor."""
    p = layout.params
    spec = next((f for f in p["fruits"] if f["name"] == fruit), None)
    if spec is None:
        raise KeyError(f"fruit {fruit!r} is not in this layout (has {[f['name'] for f in p['fruits']]})")
    pos, _ = _body_pose(model, data, fruit_body(fruit))
    bpos, bR = _body_pose(model, data, box_body(spec["box"]))
    local = bR.T @ (pos - bpos)  # box body origin: centre of the box's footprint at table height
    hx, hy = p["box_inner_half"]
    floor = p["box_floor"]
    inside = abs(local[0]) <= hx and abs(local[1]) <= hy
    low = floor <= local[2] <= floor + spec["rest_half_extent"] + 0.012
    return bool(inside and low and _free_body_speed(model, data, fruit_body(fruit)) < FRUIT_REST_SPEED)


def fruit_points(model, data, layout) -> float:
    return float(sum(fruit_in_box(model, data, layout, f["name"]) for f in layout.params["fruits"]))


# ---------------------------------------------------------------------------------------------------------
# Plug: four one-point macro-stages in order (drawer opened, plug grasped, connector aligned, inserted).
# A later stage implies the earlier ones (the plug cannot reach the socket unless the drawer was opened and
# the plug was carried there), so points = the deepest stage whose condition holds now.


def drawer_opened(model, data, layout) -> bool:
    return _joint_qpos(model, data, PLUG_DRAWER_JOINT) >= layout.params["drawer_open_threshold"]


def _peg_tip_in_hole_frame(model, data) -> tuple[np.ndarray, float]:
    """Peg tip position in the hole frame, and the yaw of the peg's long axis relative to the slot's."""
    tip = _id(model, mujoco.mjtObj.mjOBJ_SITE, PLUG_TIP_SITE)
    hole = _id(model, mujoco.mjtObj.mjOBJ_SITE, PLUG_HOLE_SITE)
    Rh = data.site_xmat[hole].reshape(3, 3)
    local = Rh.T @ (data.site_xpos[tip] - data.site_xpos[hole])
    ax = Rh.T @ data.site_xmat[tip].reshape(3, 3)[:, 0]  # peg long axis in the hole frame
    yaw = math.atan2(ax[1], ax[0])
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2  # the blade is symmetric under a half-turn
    return local, yaw


def plug_grasped(model, data, layout, arm: str = "right") -> bool:
    """Plug lifted above its rest height and lying between the two finger pads of `arm`."""
    p = layout.params
    pos, _ = _body_pose(model, data, PLUG_BODY)
    if pos[2] < p["plug_rest_z"] + p["grasp_lift"]:
        return False
    g1 = data.geom_xpos[_id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{arm}_pad1")]
    g2 = data.geom_xpos[_id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{arm}_pad2")]
    seg = g2 - g1
    t = float(np.dot(pos - g1, seg) / max(np.dot(seg, seg), 1e-12))
    dist = float(np.linalg.norm(g1 + np.clip(t, 0, 1) * seg - pos))
    return bool(0.0 <= t <= 1.0 and dist <= p["grasp_radius"])


def plug_aligned(model, data, layout) -> bool:
    """Peg tip above the hole: laterally within tolerance, yaw matched, at most `align_height` above the rim."""
    p = layout.params
    local, yaw = _peg_tip_in_hole_frame(model, data)
    return bool(
        math.hypot(local[0], local[1]) <= p["align_tol"]
        and abs(yaw) <= math.radians(p["align_yaw_tol_deg"])
        and -p["insert_depth"] <= local[2] <= p["align_height"]
    )


def plug_inserted(model, data, layout) -> bool:
    """Peg tip below the socket rim by `insert_depth`, inside the hole's inner bounds."""
    p = layout.params
    local, _ = _peg_tip_in_hole_frame(model, data)
    hx, hy = p["hole_half"]
    return bool(local[2] <= -p["insert_depth"] and abs(local[0]) <= hx and abs(local[1]) <= hy)


def plug_points(model, data, layout) -> float:
    if plug_inserted(model, data, layout):
        return 4.0
    if plug_aligned(model, data, layout):
        return 3.0
    if plug_grasped(model, data, layout):
        return 2.0
    return 1.0 if drawer_opened(model, data, layout) else 0.0


# ---------------------------------------------------------------------------------------------------------
# Vase: two points for rotation (one per half-turn of the turntable hinge, whose angle is unbounded and so
# records the net rotation so far), two for wiping (one per half whose dirt patch has been dragged down by
# sustained friction contact), one for returning the vase (full turn done, back at its start angle, released).


def vase_half_turns(model, data, layout) -> int:
    theta = _joint_qpos(model, data, VASE_HINGE)
    tol = math.radians(layout.params["turn_tol_deg"])
    return int(np.clip(math.floor((theta + tol) / math.pi), 0, 2))


def vase_half_clean(model, data, layout, half: int) -> bool:
    if half not in (0, 1):
        raise ValueError(f"vase half must be 0 or 1, got {half!r}")
    return _joint_qpos(model, data, vase_dirt_joint(half)) >= layout.params["dirt_clean_travel"]


def vase_returned(model, data, layout) -> bool:
    """Both half-turns done, the vase back at its start angle (mod a full turn) and touched by no robot body."""
    theta = _joint_qpos(model, data, VASE_HINGE)
    tol = math.radians(layout.params["turn_tol_deg"])
    if vase_half_turns(model, data, layout) < 2 or abs(theta - 2 * math.pi) > tol:
        return False
    vase = _subtree(model, _id(model, mujoco.mjtObj.mjOBJ_BODY, VASE_BODY))
    return not _bodies_in_contact(model, data, vase, robot_bodies(model))


def vase_points(model, data, layout) -> float:
    return float(
        vase_half_turns(model, data, layout)
        + vase_half_clean(model, data, layout, 0)
        + vase_half_clean(model, data, layout, 1)
        + vase_returned(model, data, layout)
    )


POINTS = {"fruit": fruit_points, "plug": plug_points, "vase": vase_points}


# ---------------------------------------------------------------------------------------------------------
# Milestones. The paper's "trial i earns s_i of S" counts a scored stage once it is reached during the trial, even
# if it is lost later (a plug aligned and then dropped keeps the alignment point). Each family's points split into
# components whose sum is the family's points now; the trial's milestone points are the sum of each component's
# running maximum over the trial (`MilestoneTracker`). Plug: one component, the deepest stage (a later stage
# implies the earlier ones). Vase: half-turns (0-2), half 0 clean, half 1 clean, returned. Fruit: one per fruit.


def plug_components(model, data, layout) -> np.ndarray:
    return np.array([plug_points(model, data, layout)])


def vase_components(model, data, layout) -> np.ndarray:
    return np.array([
        float(vase_half_turns(model, data, layout)),
        float(vase_half_clean(model, data, layout, 0)),
        float(vase_half_clean(model, data, layout, 1)),
        float(vase_returned(model, data, layout)),
    ])  # fmt: skip


def fruit_components(model, data, layout) -> np.ndarray:
    return np.array([float(fruit_in_box(model, data, layout, f["name"])) for f in layout.params["fruits"]])


COMPONENTS = {"fruit": fruit_components, "plug": plug_components, "vase": vase_components}


class MilestoneTracker:
    """Running maximum of a family's point components over a trial: `update` after every control step; `points` is
    what the trial earned by milestones, `final` the points of the last state seen (the final-state score)."""

    def __init__(self, family: str):
        if family not in COMPONENTS:
            raise ValueError(f"no milestone scoring for family {family!r}; scored families: {sorted(COMPONENTS)}")
        self.family = family
        self.best: np.ndarray | None = None
        self.last: np.ndarray | None = None

    def update(self, model, data, layout) -> None:
        c = COMPONENTS[self.family](model, data, layout)
        self.last = c
        self.best = c if self.best is None else np.maximum(self.best, c)

    def _need(self) -> None:
        if self.best is None:
            raise RuntimeError("MilestoneTracker.update was never called: no state has been scored")

    @property
    def points(self) -> float:
        self._need()
        return float(self.best.sum())

    @property
    def final(self) -> float:
        self._need()
        return float(self.last.sum())

    @property
    def components(self) -> list[float]:
        self._need()
        return [float(v) for v in self.best]
