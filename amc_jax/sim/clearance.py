"""Kinematic clearance of planned joint paths: does an arm come within a margin of the other arm or of an obstacle?

The built-in robot's geoms never collide with each other (contype 1 / conaffinity 2 in the MJCF), so two arms can
pass through one another in simulation, and a scripted path may sweep through a task object. `Clearance` keeps a
private copy of a compiled scene whose collision bits are rewritten so that MuJoCo's own collision pipeline
(`mj_kinematics` + `mj_collision`) reports exactly the pairs that matter:

  right-arm geoms   contype 1, conaffinity 2      touch the left arm and obstacles
  left-arm geoms    contype 2, conaffinity 1      touch the right arm and obstacles
  obstacles         contype 4, conaffinity 3      everything else that collides: table, floor, torso, task objects
  visual geoms      contype 0, conaffinity 0      never

(MuJoCo makes a contact when contype_a & conaffinity_b or contype_b & conaffinity_a is nonzero, so geoms of one arm
never pair with each other and obstacles never pair with obstacles; the per-body bits its broadphase filters on are
recomputed from the geoms.) Every geom gets `margin`, so any pair closer than that is reported; a body and its
parent never pair (MuJoCo's parent filter, as in the simulation: link0 stands on its shelf). An arm is the subtree
of body `{arm}_link0`.

Axis legend: T path steps, J joints of one arm (7).
"""

from __future__ import annotations

import os
import sys

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from jaxtyping import Float  # noqa: E402

from amc_jax.sim import scene as sc  # noqa: E402

RIGHT_BITS, LEFT_BITS, OBSTACLE_BITS = (1, 2), (2, 1), (4, 3)
DEFAULT_MARGIN = 0.01  # m


def _arm_of_body(model: mujoco.MjModel, roots: dict[int, str], body: int) -> str | None:
    b = body
    while b > 0:
        if b in roots:
            return roots[b]
        b = int(model.body_parentid[b])
    return None


class Clearance:
    """Clearance checks on a private copy of `model` (the scene the paths will run in)."""

    def __init__(self, model: mujoco.MjModel, info: sc.SceneInfo, *, margin: float = DEFAULT_MARGIN):
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.model = model.__copy__()
        self.info = info
        self.margin = float(margin)
        roots = {}
        for arm in sc.ARMS:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_link0")
            if b < 0:
                raise ValueError(f"scene has no body {arm}_link0 (WORKSPACE 'The built-in robot')")
            roots[b] = arm
        m = self.model
        self.geom_arm = []
        for g in range(m.ngeom):
            if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                self.geom_arm.append(None)
                continue
            arm = _arm_of_body(m, roots, int(m.geom_bodyid[g]))
            self.geom_arm.append(arm or "obstacle")
            bits = {"right": RIGHT_BITS, "left": LEFT_BITS}.get(arm, OBSTACLE_BITS)
            m.geom_contype[g], m.geom_conaffinity[g] = bits
        # The broadphase filters body pairs by the OR of their geoms' bits, fixed at compile time: recompute it.
        m.body_contype[:], m.body_conaffinity[:] = 0, 0
        for g in range(m.ngeom):
            m.body_contype[m.geom_bodyid[g]] |= m.geom_contype[g]
            m.body_conaffinity[m.geom_bodyid[g]] |= m.geom_conaffinity[g]
        m.geom_margin[:] = self.margin
        m.geom_gap[:] = 0.0
        self.data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, self.data)  # objects at their initial placement (qpos0)

    def set_pose(self, q: dict[str, np.ndarray], gripper: dict[str, float] | None = None) -> None:
        """Arm joints {arm: (7,)} (arms not given keep their current joints) and gripper openings in [0, 1]."""
        for arm, qa in q.items():
            ids = self.info.arms[arm]
            self.data.qpos[ids.qpos_adr] = np.asarray(qa, dtype=np.float64)
        for arm, g in (gripper or {}).items():
            ids = self.info.arms[arm]
            self.data.qpos[ids.finger_qpos_adr] = float(np.clip(g, 0.0, 1.0)) * ids.finger_travel
        mujoco.mj_kinematics(self.model, self.data)

    def contacts(self) -> list[tuple[str, str, float]]:
        """(owner a, owner b, distance) of every pair within the margin at the current pose; owners are
        "right", "left" or "obstacle"."""
        mujoco.mj_collision(self.model, self.data)
        out = []
        for c in self.data.contact[: self.data.ncon]:
            a, b = self.geom_arm[c.geom1], self.geom_arm[c.geom2]
            out.append((a, b, float(c.dist)))
        return out

    def path_clear(
        self,
        paths: dict[str, Float[np.ndarray, "T J"]],
        gripper: dict[str, float] | None = None,
        *,
        stride: int = 3,
    ) -> bool:
        """True when no arm comes within the margin of the other arm or an obstacle at every `stride`-th step of the
        joint paths (and at the last step); arms without a path must have been placed with `set_pose` first."""
        lengths = {len(p) for p in paths.values()}
        if len(lengths) > 1:
            raise ValueError(f"paths must have equal lengths, got {sorted(lengths)}")
        n = lengths.pop() if lengths else 0
        steps = sorted(set(range(0, n, max(int(stride), 1))) | ({n - 1} if n else set()))
        self.set_pose({}, gripper)
        if not steps:
            return not self.contacts()
        for t in steps:
            self.set_pose({arm: p[t] for arm, p in paths.items()})
            if self.contacts():
                return False
        return True
