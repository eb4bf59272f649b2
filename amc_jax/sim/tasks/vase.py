"""Bimanual vase wiping ("Vase", paper Sec. Experiments): stabilization, rotation and sustained wiping contact.

Scene: a vase (cylindrical body with a narrow neck) stands on a turntable hinge (vertical axis, unbounded angle,
light friction). Each half of its surface carries a dirt patch: a thin pad on a friction-loaded slide joint along
the vase's axis, so only sustained frictional contact pressed against it drags it down; the slide position is the
physical record of how much of that half has been wiped.

Expert (subtasks `vocab.VASE_SUBTASKS`): the left arm grasps the neck from above and holds it (stabilize); the
right arm, fingers closed and pointing at the vase, presses on the facing dirt patch and strokes down (wipe); the
left arm twists the vase a half-turn about the hinge axis (rotate); the right arm wipes the other half; the left
arm regrasps and twists the second half-turn (rotate); both arms let go and retreat (return: the vase is back at
its start angle after the full turn).

Progress (`scoring.vase_points`, 5 points): one per half-turn of the hinge, one per clean half, one for the return.
World frame = robot base frame; lengths in metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import mujoco
import numpy as np

from amc_jax.sim import scene as sc
from amc_jax.sim import scoring
from amc_jax.sim import vocab
from amc_jax.sim.tasks.base import SPLITS
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task
from amc_jax.sim.tasks.fruit import Motion
from amc_jax.sim.tasks.fruit import topdown_rot

T0 = sc.TABLE_TOP_Z
CYL = mujoco.mjtGeom.mjGEOM_CYLINDER
BOX = mujoco.mjtGeom.mjGEOM_BOX

VASE_R = 0.045
VASE_H = 0.12  # body height (bottom at the table)
NECK_R = 0.015
NECK_TOP = 0.19
DIRT_T = 0.003  # half thickness (radial)
DIRT_Z0 = 0.10  # dirt patch centre height at the start
DIRT_TRAVEL = 0.05
DIRT_CLEAN = 0.03  # slide travel that counts as a clean half
NECK_GRASP_Z = 0.165
VASE_X_TRAIN, VASE_X_OOD = (0.50, 0.55), (0.59, 0.63)
VASE_Y = (-0.01, 0.05)
OOD_VASE_X_ABOVE = 0.57
WIPE_PRESS = 0.003  # commanded penetration of the fingertips into the dirt patch
WIPE_STROKE = 0.06  # past the patch's 5 cm travel: the patch ends at its stop


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wipe_rot() -> np.ndarray:
    """link7 orientation with the gripper pointing along +x (at the vase), fingers closing along world y."""
    # hand frame: z = +x (approach), y = +y (fingers), x = y cross z
    z = np.array([1.0, 0.0, 0.0])
    y = np.array([0.0, 1.0, 0.0])
    hand = np.stack([np.cross(y, z), y, z], axis=1)
    c = math.sqrt(0.5)
    return hand @ np.array([[c, -c, 0.0], [c, c, 0.0], [0.0, 0.0, 1.0]])


class VaseTask(Task):
    family = "vase"
    max_points = 5.0
    max_steps = 540

    # ------------------------------------------------------------------ layout
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        vx = VASE_X_TRAIN if split == "train" else VASE_X_OOD
        params = {
            "vase": [float(rng.uniform(*vx)), float(rng.uniform(*VASE_Y))],
            "vase_yaw": float(rng.uniform(-0.15, 0.15)),
            # scoring geometry (scoring.vase_points)
            "turn_tol_deg": 12.0,
            "dirt_clean_travel": DIRT_CLEAN,
        }
        return Layout(family=self.family, split=split, seed=int(rng.integers(2**31)), params=params)

    @staticmethod
    def is_ood_layout(layout: Layout) -> bool:
        return layout.params["vase"][0] > OOD_VASE_X_ABOVE

    # ------------------------------------------------------------------ scene
    def add_objects(self, spec: mujoco.MjSpec, layout: Layout) -> None:
        p = layout.params
        yaw = p["vase_yaw"]
        vase = spec.worldbody.add_body(
            name=scoring.VASE_BODY,
            pos=[p["vase"][0], p["vase"][1], T0],
            quat=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
        )
        vase.add_joint(
            name=scoring.VASE_HINGE, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=0.05,
            frictionloss=0.03, armature=0.002,
        )  # fmt: skip
        blue = [0.25, 0.45, 0.75, 1]
        vase.add_geom(name="vase_body", type=CYL, size=[VASE_R, VASE_H / 2], pos=[0, 0, VASE_H / 2 + 0.001],
                      mass=0.4, rgba=blue)  # fmt: skip
        neck_h = NECK_TOP - VASE_H
        vase.add_geom(name="vase_neck", type=CYL, size=[NECK_R, neck_h / 2], pos=[0, 0, VASE_H + neck_h / 2],
                      mass=0.05, rgba=blue, condim=4, friction=[1.2, 0.02, 0.001])  # fmt: skip
        for half, ang in ((0, math.pi), (1, 0.0)):
            c, s = math.cos(ang), math.sin(ang)
            dirt = vase.add_body(
                name=f"vase_dirt{half}",
                pos=[c * (VASE_R + DIRT_T), s * (VASE_R + DIRT_T), DIRT_Z0],
                quat=[math.cos(ang / 2), 0, 0, math.sin(ang / 2)],
                gravcomp=1.0,  # a friction-loss joint creeps under a steady load (soft constraint): remove gravity's
            )
            dirt.add_joint(
                name=scoring.vase_dirt_joint(half), type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, -1],
                range=[0, DIRT_TRAVEL], frictionloss=1.5, damping=1.0, armature=0.05,
            )  # fmt: skip
            dirt.add_geom(
                name=f"vase_dirt{half}_geom", type=BOX, size=[DIRT_T, 0.014, 0.012], mass=0.002,
                rgba=[0.45, 0.33, 0.2, 1], friction=[1.2, 0.01, 0.001],
            )  # fmt: skip

    # ------------------------------------------------------------------ scoring
    def progress(self, env, layout: Layout) -> float:
        return scoring.vase_points(env.model, env.data, layout)

    # ------------------------------------------------------------------ expert
    def expert(self, env, layout: Layout, rng: np.random.Generator) -> Iterator[tuple[str, np.ndarray]]:
        m = Motion(env)
        s_stab, s_rot, s_wipe, s_ret = vocab.VASE_SUBTASKS
        vp, vR = env.body_pose(scoring.VASE_BODY)
        yaw0 = math.atan2(vR[1, 0], vR[0, 0])
        axis = np.array([vp[0], vp[1]])
        neck = np.array([vp[0], vp[1], T0 + NECK_GRASP_Z])
        psi0 = self._twist_start(m, neck)
        R_neck = topdown_rot([math.cos(psi0), math.sin(psi0), 0.0])
        R_w = wipe_rot()
        face_x = vp[0] - VASE_R - 2 * DIRT_T  # dirt patch outer face (the facing half is on the -x side)
        tip = 0.019  # fingertips beyond the TCP
        wipe_top = np.array([face_x - tip - 0.02, vp[1], T0 + DIRT_Z0 + 0.006])
        # stabilize: left grasps the neck; meanwhile the right arm gets ready in front of the vase
        yield from m.move(s_stab, 26, left=(neck + [0, 0, 0.08], R_neck), g_left=0.8, right=(wipe_top, R_w),
                          g_right=0.0)  # fmt: skip
        yield from m.move(s_stab, 12, left=(neck, R_neck))
        yield from m.hold(s_stab, 3)
        yield from m.move(s_stab, 8, g_left=0.0)
        yield from m.hold(s_stab, 3)
        yield from self._wipe(m, s_wipe, face_x, tip, vp[1])
        yield from self._twist(m, env, s_rot, axis, yaw0, math.pi, 34)
        yield from self._wipe(m, s_wipe, face_x, tip, vp[1])
        # second half-turn: let go, unwind the wrist in the air, regrasp, twist again
        yield from m.move(s_rot, 6, g_left=0.8)
        p_now, _ = m.pose("left")
        yield from m.move(s_rot, 8, left=(p_now + [0, 0, 0.06], m.pose("left")[1]))
        vp2, _ = env.body_pose(scoring.VASE_BODY)
        neck2 = np.array([vp2[0], vp2[1], T0 + NECK_GRASP_Z])
        yield from self._turn_in_air(m, s_rot, neck2 + [0, 0, 0.06], R_neck, 20)
        yield from m.move(s_rot, 8, left=(neck2, R_neck))
        yield from m.hold(s_rot, 2)
        yield from m.move(s_rot, 8, g_left=0.0)
        yield from m.hold(s_rot, 2)
        yield from self._twist(m, env, s_rot, axis, yaw0, 2 * math.pi, 34)
        # return: release and retreat; the vase is back at its start angle
        yield from m.move(s_ret, 6, g_left=0.8)
        p_now, R_now = m.pose("left")
        yield from m.move(s_ret, 10, left=(p_now + [0, 0, 0.08], R_now), right=(wipe_top - [0.08, 0, -0.05], R_w))
        yield from m.move(s_ret, 20, q_left=sc.HOME_Q["left"], q_right=sc.HOME_Q["right"], g_right=1.0)

    # --- pieces
    def _wipe(self, m: Motion, text: str, face_x: float, tip: float, y: float):
        """Approach the facing dirt patch, press the fingertips on it and stroke down, then back off."""
        R_w = wipe_rot()
        x_press = face_x - tip + WIPE_PRESS
        top = np.array([x_press, y, T0 + DIRT_Z0 + 0.006])
        yield from m.move(text, 12, right=(top - [0.02, 0, 0], R_w))
        yield from m.move(text, 8, right=(top, R_w))
        yield from m.hold(text, 2)
        yield from m.move(text, 30, right=(top - [0, 0, WIPE_STROKE], R_w))
        yield from m.move(text, 7, right=(top - [0.03, 0, WIPE_STROKE], R_w))
        yield from m.hold(text, 2)  # clear of the patch before moving up, or the lagging fingers drag it back up
        yield from m.move(text, 8, right=(top - [0.035, 0, -0.004], R_w))

    def _twist(self, m: Motion, env, text: str, axis_xy, yaw0: float, target: float, steps: int):
        """Turn the held vase to `target` (rad, relative to its start yaw0, unwrapped): the TCP circles the hinge
        axis and yaws by the missing angle; the vase's visible yaw is re-read after each pass and small
        corrections follow, because the held neck slips a little in the soft-contact grasp."""
        near = target - math.pi  # each call turns a half-turn: unwrap the start near the previous half
        for n in (steps, 10, 8):
            now = self._vase_angle(env, yaw0, near)
            near = target  # after the first pass the vase is close to the target
            missing = target - now
            if abs(missing) < math.radians(2.0):
                return
            p0, R0 = m.pose("left")
            c = np.array([axis_xy[0], axis_xy[1], p0[2]])
            for i in range(1, n + 1):
                s = 0.5 - 0.5 * math.cos(math.pi * i / n)
                Rz = _rz(missing * s)
                m.q["left"] = m.solve("left", c + Rz @ (p0 - c), Rz @ R0)
                yield text, m.action()
            yield from m.hold(text, 3)

    @staticmethod
    def _vase_angle(env, yaw0: float, near: float) -> float:
        """The vase's yaw relative to its start (from its pose, as a camera would see it), unwrapped near `near`."""
        R = env.body_pose(scoring.VASE_BODY)[1]
        a = math.atan2(R[1, 0], R[0, 0]) - yaw0
        return a + 2 * math.pi * round((near - a) / (2 * math.pi))

    def _turn_in_air(self, m: Motion, text: str, p_goal, R_goal, steps: int):
        """Unwind the wrist (open hand, above the neck) back to the grasp yaw, the same way round it came."""
        p0, R0 = m.pose("left")
        # R0 = R_goal Rz(dyaw) in link7's own frame, whose z points down: the counter-clockwise (world) twist
        # left dyaw near -pi, so unwind from a negative dyaw back to 0 (clockwise in the world)
        rel = R_goal.T @ R0
        dyaw = math.atan2(rel[1, 0], rel[0, 0])
        if dyaw > 0:
            dyaw -= 2 * math.pi
        for i in range(1, steps + 1):
            s = 0.5 - 0.5 * math.cos(math.pi * i / steps)
            R = R_goal @ _rz(dyaw * (1 - s))
            m.q["left"] = m.solve("left", (1 - s) * p0 + s * np.asarray(p_goal), R)
            yield text, m.action()

    def _twist_start(self, m: Motion, neck) -> float:
        """A grasp yaw from which the wrist can turn the vase a full half-turn counter-clockwise within its joint
        limits (IK-checked along the way, no physics)."""
        ik = m.env.ik
        for k in range(24):
            psi = -math.pi + k * (2 * math.pi / 24)
            R = topdown_rot([math.cos(psi), math.sin(psi), 0.0])
            q = ik.solve("left", neck + [0, 0, 0.08], R, m.q["left"])
            q = ik.solve("left", neck, R, q)
            ok = ik.last_error[0] < 1e-3
            for j in range(1, 15):  # a half-turn plus margin for the slip corrections
                if not ok:
                    break
                q = ik.solve("left", neck, _rz((math.pi + 0.5) * j / 14) @ R, q)
                ok = ik.last_error[0] < 1e-3 and ik.last_error[1] < 1e-2
            if ok:
                return psi
        raise RuntimeError("no grasp yaw lets the left wrist turn the vase a half-turn; is the vase reachable?")
