"""Drawer retrieval and plug insertion ("Plug", paper Sec. Experiments): a contact-rich, force-resolved task.

Scene: a cabinet on the right of the table holds a drawer on a slide joint (a pull bar in front); in the drawer a
plug (a box-shaped adapter with a blade-shaped peg underneath) rests on a two-block rack. A socket stands between
the arms: a slot made of four boxes, `CLEARANCE` wider than the blade in both directions, rotated 90 deg from the
plug's stored orientation. The socket's true pose is its nominal pose plus a hidden offset of SOCKET_OFFSET
(3-5 mm: a fraction of a pixel at 96x96, so vision cannot resolve it); along at least one slot axis the offset
exceeds the per-side clearance, so a descent at the nominal pose always lands the blade on the rim and only
contact, read from the wrist wrench, finishes the insertion.

Expert (right arm; subtasks `vocab.PLUG_SUBTASKS`): pinch the pull bar and pull the drawer open; top-down friction
grasp of the plug; 90 deg wrist rotation ("reorient"); move the blade above the nominal hole ("align"); guarded
descent until the wrist F/T force departs from its free-motion level by CONTACT_FORCE, then a force-regulated
spiral search: the commanded height follows the measured press force (held near PRESS_FORCE) while the blade
sweeps an Archimedean spiral whose pitch is below twice the clearance, until the blade drops into the slot; push
home and release ("insert"). The recorded wrench thus carries the contact onset, the press during the search and
the release when the blade falls in.

Progress (`scoring.plug_points`): four one-point macro-stages, drawer opened, plug grasped, connector aligned,
inserted. World frame = robot base frame; lengths in metres.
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
from amc_jax.sim.tasks.fruit import choose_grip

T0 = sc.TABLE_TOP_Z
BOX = mujoco.mjtGeom.mjGEOM_BOX

# Drawer (in the drawer body frame; x towards the cabinet back, the drawer opens towards -x i.e. the robot).
DRAWER_HALF = (0.07, 0.065)  # floor half extents
DRAWER_WALL_H = 0.045
DRAWER_TRAVEL = 0.15
DRAWER_OPEN = 0.14  # how far the expert pulls
HANDLE_LEN = 0.07  # pull bar length along x, from the drawer front
HANDLE_X = -0.125  # grasp point on the bar, relative to the drawer centre
HANDLE_Z = 0.04
CABINET_HALF = (0.08, 0.08)
CABINET_TOP_Z = 0.068
# Plug (in the plug body frame; x = blade long axis).
PLUG_HALF = (0.02, 0.0125, 0.0125)
PEG_HALF = (0.006, 0.0025, 0.007)
RACK_TOP = 0.026  # plug body bottom height above the table when stored
# Socket (socket body frame; x = slot long axis).
CLEARANCE = 0.004  # total, per direction (2 mm a side)
SOCKET_H = 0.025
SOCKET_HALF = 0.03
SOCKET_OFFSET = (0.003, 0.005)  # |hidden offset| range (m)

CAB_X, CAB_Y = (0.66, 0.70), (-0.32, -0.25)
SOCKET_X_TRAIN, SOCKET_X_OOD = (0.50, 0.56), (0.42, 0.46)
SOCKET_Y = (-0.06, 0.03)
OOD_SOCKET_X_BELOW = 0.48

CONTACT_FORCE = 2.5  # N above the free-motion level = contact
PRESS_DEPTH = 0.0015  # initial command below the contact height when the search starts
PRESS_FORCE = 3.0  # N the search keeps pressing with
SPIRAL_PITCH = 0.0025  # m between spiral turns (< 2 x the 2 mm a-side clearance)
SPIRAL_SPEED = 0.0005  # m of arc per control step
SEARCH_STEPS = 200


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class PlugTask(Task):
    family = "plug"
    max_points = 4.0
    max_steps = 540

    # ------------------------------------------------------------------ layout
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        cab = [float(rng.uniform(*CAB_X)), float(rng.uniform(*CAB_Y))]
        sx = SOCKET_X_TRAIN if split == "train" else SOCKET_X_OOD
        nominal = [float(rng.uniform(*sx)), float(rng.uniform(*SOCKET_Y))]
        ang = rng.uniform(0, 2 * math.pi)
        mag = rng.uniform(*SOCKET_OFFSET)
        offset = [float(mag * math.cos(ang)), float(mag * math.sin(ang))]
        socket_yaw = math.pi / 2 + float(rng.uniform(-0.08, 0.08))
        params = {
            "cabinet": cab,
            "plug_in_drawer": [float(rng.uniform(-0.006, 0.006)), float(rng.uniform(-0.006, 0.006))],
            "plug_yaw": float(rng.uniform(-0.12, 0.12)),
            "socket_nominal": nominal,  # what the camera shows (coarse)
            "socket_offset": offset,  # hidden: the true socket is nominal + offset
            "socket_yaw": socket_yaw,
            # scoring geometry (scoring.plug_points)
            "drawer_open_threshold": 0.10,
            "plug_rest_z": T0 + RACK_TOP + PLUG_HALF[2],
            "grasp_lift": 0.02,
            "grasp_radius": 0.02,
            "align_tol": 0.006,
            "align_yaw_tol_deg": 15.0,
            "align_height": 0.03,
            "insert_depth": 0.008,
            "hole_half": [PEG_HALF[0] + CLEARANCE / 2, PEG_HALF[1] + CLEARANCE / 2],
        }
        return Layout(family=self.family, split=split, seed=int(rng.integers(2**31)), params=params)

    @staticmethod
    def is_ood_layout(layout: Layout) -> bool:
        return layout.params["socket_nominal"][0] < OOD_SOCKET_X_BELOW

    # ------------------------------------------------------------------ scene
    def add_objects(self, spec: mujoco.MjSpec, layout: Layout) -> None:
        p = layout.params
        wb = spec.worldbody
        grey, wood = [0.55, 0.55, 0.6, 1], [0.6, 0.45, 0.3, 1]
        cab = wb.add_body(name="cabinet", pos=[p["cabinet"][0], p["cabinet"][1], T0])
        cx, cy = CABINET_HALF
        cab.add_geom(name="cabinet_top", type=BOX, size=[cx, cy, 0.004], pos=[0, 0, CABINET_TOP_Z + 0.004], rgba=wood)
        for k, sgn in enumerate((1, -1)):
            cab.add_geom(
                name=f"cabinet_side{k}",
                type=BOX,
                size=[cx, 0.004, CABINET_TOP_Z / 2],
                pos=[0, sgn * (cy - 0.004), CABINET_TOP_Z / 2],
                rgba=wood,
            )
        cab.add_geom(
            name="cabinet_back", type=BOX, size=[0.004, cy, CABINET_TOP_Z / 2], pos=[cx - 0.004, 0, CABINET_TOP_Z / 2],
            rgba=wood,
        )  # fmt: skip
        # The drawer is the cabinet's child: MuJoCo filters parent-child contacts, and the slide joint holds it.
        dr = cab.add_body(name="drawer", pos=[0, 0, 0])
        dr.add_joint(
            name=scoring.PLUG_DRAWER_JOINT,
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[-1, 0, 0],
            range=[0, DRAWER_TRAVEL],
            damping=6.0,
            frictionloss=1.5,
            armature=0.05,
        )
        hx, hy = DRAWER_HALF
        dr.add_geom(name="drawer_floor", type=BOX, size=[hx, hy, 0.004], pos=[0, 0, 0.006], mass=0.3, rgba=grey)
        for k, sgn in enumerate((1, -1)):
            dr.add_geom(
                name=f"drawer_side{k}",
                type=BOX,
                size=[hx, 0.003, DRAWER_WALL_H / 2],
                pos=[0, sgn * (hy - 0.003), DRAWER_WALL_H / 2 + 0.002],
                mass=0.05,
                rgba=grey,
            )
            dr.add_geom(
                name=f"drawer_end{k}",
                type=BOX,
                size=[0.003, hy, DRAWER_WALL_H / 2],
                pos=[sgn * (hx - 0.003), 0, DRAWER_WALL_H / 2 + 0.002],
                mass=0.05,
                rgba=grey,
            )
            dr.add_geom(  # rack blocks the stored plug rests on, the blade hanging between them
                name=f"drawer_rack{k}",
                type=BOX,
                size=[0.004, 0.008, (RACK_TOP - 0.010) / 2],
                pos=[p["plug_in_drawer"][0] + sgn * 0.0145, p["plug_in_drawer"][1], 0.010 + (RACK_TOP - 0.010) / 2],
                mass=0.01,
                rgba=[0.3, 0.3, 0.35, 1],
            )
        # Pull bar sticking out towards the robot: pinched from above across its width (fingers along y), so the
        # hand's long side runs along y and stays clear of the cabinet's top plate.
        dr.add_geom(
            name="drawer_handle", type=BOX, size=[HANDLE_LEN / 2, 0.007, 0.008],
            pos=[-hx - HANDLE_LEN / 2, 0, HANDLE_Z], mass=0.02, rgba=[0.2, 0.2, 0.2, 1], friction=[1.2, 0.01, 0.001],
        )  # fmt: skip
        # Plug: free body, blade peg below the housing.
        px, py = p["cabinet"][0] + p["plug_in_drawer"][0], p["cabinet"][1] + p["plug_in_drawer"][1]
        plug = wb.add_body(
            name=scoring.PLUG_BODY,
            pos=[px, py, T0 + RACK_TOP + PLUG_HALF[2] + 0.0005],
            quat=_yaw_quat(p["plug_yaw"]),
        )
        plug.add_freejoint(name="plug_free")
        plug.add_geom(
            name="plug_housing", type=BOX, size=list(PLUG_HALF), mass=0.05, rgba=[0.95, 0.95, 0.92, 1],
            condim=4, friction=[1.0, 0.01, 0.001],
        )  # fmt: skip
        plug.add_geom(
            name="plug_peg",
            type=BOX,
            size=list(PEG_HALF),
            pos=[0, 0, -PLUG_HALF[2] - PEG_HALF[2]],
            mass=0.005,
            rgba=[0.8, 0.65, 0.2, 1],
            friction=[0.3, 0.005, 0.0001],  # metal blade on plastic: low friction so it slides into the slot
        )
        plug.add_site(name=scoring.PLUG_TIP_SITE, pos=[0, 0, -PLUG_HALF[2] - 2 * PEG_HALF[2]], size=[0.002, 0, 0])
        # Socket: true pose = nominal + hidden offset.
        sx = p["socket_nominal"][0] + p["socket_offset"][0]
        sy = p["socket_nominal"][1] + p["socket_offset"][1]
        so = wb.add_body(name=scoring.PLUG_SOCKET_BODY, pos=[sx, sy, T0], quat=_yaw_quat(p["socket_yaw"]))
        hx, hy = p["hole_half"]
        S = SOCKET_HALF
        dark = [0.15, 0.15, 0.17, 1]
        walls = [
            ((S + hx) / 2, 0, (S - hx) / 2, S),  # +x block
            (-(S + hx) / 2, 0, (S - hx) / 2, S),
            (0, (S + hy) / 2, hx, (S - hy) / 2),  # +y block between the x blocks
            (0, -(S + hy) / 2, hx, (S - hy) / 2),
        ]
        for k, (wx, wy, ax, ay) in enumerate(walls):
            so.add_geom(
                name=f"socket_wall{k}", type=BOX, size=[ax, ay, SOCKET_H / 2], pos=[wx, wy, SOCKET_H / 2], rgba=dark,
                friction=[0.3, 0.005, 0.0001],
            )  # fmt: skip
        so.add_site(name=scoring.PLUG_HOLE_SITE, pos=[0, 0, SOCKET_H], size=[0.002, 0, 0])

    # ------------------------------------------------------------------ scoring
    def progress(self, env, layout: Layout) -> float:
        return scoring.plug_points(env.model, env.data, layout)

    # ------------------------------------------------------------------ expert
    def expert(self, env, layout: Layout, rng: np.random.Generator) -> Iterator[tuple[str, np.ndarray]]:
        p = layout.params
        m = Motion(env)
        arm = "right"
        s_open, s_pick, s_reorient, s_align, s_insert = vocab.PLUG_SUBTASKS
        # --- open the drawer: pinch the pull bar across its width (fingers along y) and pull
        hp, _ = env.body_pose("drawer")
        handle = hp + np.array([HANDLE_X, 0.0, HANDLE_Z])
        R_h = choose_grip(m, arm, handle + [0, 0, 0.08], [0.0, 1.0, 0.0])
        yield from m.move(s_open, 26, right=(handle + [0, 0, 0.08], R_h), g_right=0.5)
        yield from m.move(s_open, 12, right=(handle, R_h))
        yield from m.hold(s_open, 3)
        yield from m.move(s_open, 8, g_right=0.0)
        yield from m.move(s_open, 36, right=(handle - [DRAWER_OPEN, 0, 0], R_h))
        yield from m.hold(s_open, 3)
        yield from m.move(s_open, 6, g_right=0.6)
        yield from m.move(s_open, 8, right=(handle - [DRAWER_OPEN, 0, -0.06], R_h))
        # --- pick up the plug (its pose from physics, i.e. what a camera would give)
        pp, pR = env.body_pose(scoring.PLUG_BODY)
        u = pR[:, 1]  # fingers across the housing's short side
        R_g = choose_grip(m, arm, pp + [0, 0, 0.08], u)
        yield from m.move(s_pick, 22, right=(pp + [0, 0, 0.08], R_g), g_right=0.62)
        yield from m.move(s_pick, 14, right=(pp + [0, 0, 0.002], R_g))
        yield from m.hold(s_pick, 4)
        yield from m.move(s_pick, 10, g_right=0.0)
        yield from m.hold(s_pick, 3)
        yield from m.move(s_pick, 14, right=(pp + [0, 0, 0.09], R_g))
        # plug pose relative to the TCP, measured once it hangs in the fingers
        tcp_p, tcp_R = env.tcp_pose(arm)
        tip_w = _site_pos(env, scoring.PLUG_TIP_SITE)
        plug_R = env.body_pose(scoring.PLUG_BODY)[1]
        tip_in_tcp = tcp_R.T @ (tip_w - tcp_p)
        plug_in_tcp = tcp_R.T @ plug_R
        # --- reorient: turn the blade's long axis onto the slot's (nominal socket yaw; the blade is symmetric)
        hole_c = np.array([p["socket_nominal"][0], p["socket_nominal"][1], T0 + SOCKET_H])
        cur_p = m.pose(arm)[0]
        best = None
        for flip in (0.0, math.pi):
            R_plug = _rz(p["socket_yaw"] + flip)
            R_tcp = R_plug @ plug_in_tcp.T
            q = env.ik.solve(arm, cur_p, R_tcp, m.q[arm])
            key = (round(env.ik.last_error[0] + 0.1 * env.ik.last_error[1], 3), float(np.abs(q - m.q[arm]).sum()))
            if best is None or key < best[0]:
                best = (key, R_tcp)
        R_ins = best[1]
        yield from m.move(s_reorient, 24, right=(cur_p, R_ins))

        # --- align: blade tip 12 mm above the nominal hole centre
        def tcp_for_tip(tip):
            return np.asarray(tip, float) - R_ins @ tip_in_tcp

        yield from m.move(s_align, 30, right=(tcp_for_tip(hole_c + [0, 0, 0.012]), R_ins))
        yield from m.hold(s_align, 8)
        # --- insert: guarded descent, then a wrench-guided compliant search
        ft_site = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_ft_site")

        def wrench_world(obs):
            w = obs["wrench"][:, 0].mean(axis=0)  # arm axis [right, left]
            R = env.data.site_xmat[ft_site].reshape(3, 3)
            return R @ w[:3], R @ w[3:]

        obs = env.observe(render=False)
        f0, t0 = wrench_world(obs)
        state = {"target": hole_c + [0, 0, 0.012]}

        def guarded_descent(max_steps):
            """Lower 0.6 mm per step (18 mm/s) until the force departs from its free-motion level."""
            for _ in range(max_steps):
                state["target"] = state["target"] - [0, 0, 0.0006]
                yield s_insert, _act(m, arm, tcp_for_tip(state["target"]), R_ins)
                f, _t = wrench_world(env.observe(render=False))
                if np.linalg.norm(f - f0) > CONTACT_FORCE:
                    return

        def dropped(z_contact):
            return _site_pos(env, scoring.PLUG_TIP_SITE)[2] < z_contact - 0.0015

        yield from guarded_descent(40)
        z_contact = float(_site_pos(env, scoring.PLUG_TIP_SITE)[2])
        # Force-regulated spiral search around the nominal centre: keep the measured press force near
        # PRESS_FORCE (the wrench closes the loop on height), sweep an Archimedean spiral whose pitch is below
        # twice the clearance so it passes over the hole, and stop when the blade drops into the slot.
        centre = state["target"][:2].copy()
        theta = 0.0
        state["target"][2] = z_contact - PRESS_DEPTH
        for _ in range(SEARCH_STEPS):
            if dropped(z_contact):
                break
            f, _t = wrench_world(env.observe(render=False))
            press = -(f - f0)[2]
            state["target"][2] += 0.0004 * float(np.clip((press - PRESS_FORCE) / PRESS_FORCE, -1.0, 1.0))
            r = SPIRAL_PITCH * theta / (2 * math.pi)
            theta += SPIRAL_SPEED / max(r, SPIRAL_SPEED)
            state["target"][:2] = centre + r * np.array([math.cos(theta), math.sin(theta)])
            yield s_insert, _act(m, arm, tcp_for_tip(state["target"]), R_ins)
        # push home, release, retreat
        tip_now = _site_pos(env, scoring.PLUG_TIP_SITE)
        home = np.array([tip_now[0], tip_now[1], T0 + SOCKET_H - 2 * PEG_HALF[2] + 0.001])  # housing 1 mm above the rim
        yield from m.move(s_insert, 12, right=(tcp_for_tip(home), R_ins))
        yield from m.hold(s_insert, 3)
        yield from m.move(s_insert, 6, g_right=0.6)
        yield from m.move(s_insert, 10, right=(tcp_for_tip(home) + [0, 0, 0.08], R_ins))


def _act(m: Motion, arm: str, p, R) -> np.ndarray:
    m.q[arm] = m.solve(arm, p, R)
    return m.action()


def _site_pos(env, name: str) -> np.ndarray:
    return env.data.site_xpos[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, name)].copy()
