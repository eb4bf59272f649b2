"""Multi-fruit sorting (paper Sec. Experiments, "Multi-fruit sorting" and "OOD fruit ordering").

Three fruits of distinct colour and shape (`vocab.FRUITS`: apple red sphere, banana yellow capsule, lime green
ellipsoid, kiwi brown cylinder) lie on the table, each on one arm's side; two or three open-top boxes
(`vocab.BOX_COLORS`) stand in a row. The layout fixes which box each fruit goes to and the order; the arm for a
fruit is the one on its side of the table. Subtasks are `vocab.fruit_pick(fruit, arm)` then
`vocab.fruit_place(fruit, colour)` per fruit. One point per fruit resting inside its box (`scoring.fruit_points`).

Splits: train draws the box row far from the robot (x in BOX_X_TRAIN) and the fruits near it (FRUIT_X_TRAIN); ood
swaps the two regions (boxes near, fruits far). The regions are disjoint with margins, so
`FruitTask.is_ood_layout` separates the splits exactly.

This module also holds `Motion`, the small joint-target scripting helper the other family experts share.
World frame = robot base frame (the base body is at the origin); lengths in metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import mujoco
import numpy as np

from amc_jax.sim import scene as sc
from amc_jax.sim import scoring
from amc_jax.sim import vocab
from amc_jax.sim.control import slerp
from amc_jax.sim.tasks.base import SPLITS
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task

# ---------------------------------------------------------------------------------------------------------
# Scripting helper shared by the experts.


def topdown_rot(u) -> np.ndarray:
    """link7 orientation (3, 3) for a gripper pointing straight down whose fingers close along horizontal u.

    The hand is link7 turned -45 deg about z (robot MJCF) and its fingers slide along the hand's y, so the hand
    frame is (y = u, z = down) and link7 = hand @ Rz(+45 deg).
    """
    u = np.asarray(u, dtype=np.float64).copy()
    u[2] = 0.0
    n = np.linalg.norm(u)
    if n < 1e-9:
        raise ValueError(f"finger direction must have a horizontal component, got {u}")
    y = u / n
    z = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    hand = np.stack([x, y, z], axis=1)
    c = math.sqrt(0.5)
    return hand @ np.array([[c, -c, 0.0], [c, c, 0.0], [0.0, 0.0, 1.0]])


def _quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _mat(q) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


def choose_grip(motion: "Motion", arm: str, p, u) -> np.ndarray:
    """Of the two equivalent top-down grips along +u / -u at position p, the one IK reaches best from the
    commanded joints (a rotation the short way round can run joint 7 into its limit; the other way then works),
    ties broken by the smaller joint motion."""
    best = None
    for sgn in (1.0, -1.0):
        R = topdown_rot(sgn * np.asarray(u, dtype=np.float64))
        q = motion.env.ik.solve(arm, np.asarray(p, dtype=np.float64), R, motion.q[arm])
        err = float(motion.env.ik.last_error[0]) + 0.1 * float(motion.env.ik.last_error[1])
        key = (round(err, 3), float(np.abs(q - motion.q[arm]).sum()))
        if best is None or key < best[0]:
            best = (key, R)
    return best[1]


NULLSPACE_GAIN = 0.2  # fraction of the posture error removed per control step


def _ease(s: float) -> float:
    return 0.5 - 0.5 * math.cos(math.pi * s)  # zero velocity at both ends: no jerk into grasps


class Motion:
    """Commanded joint targets of both arms plus grippers; `move` yields one 16-D action per 30 Hz step.

    Paths are interpolated from the *commanded* pose (not the measured one) so that the position-controller lag
    does not accumulate; IK warm-starts at the previous target, so consecutive targets stay close and the joint
    limits (enforced by `ArmIK`) are respected at every step.
    """

    def __init__(self, env):
        self.env = env
        parts = sc.split_state16(env.last_action)
        self.q = {arm: np.asarray(parts[arm][0], dtype=np.float64).copy() for arm in sc.ARMS}
        self.g = {arm: float(parts[arm][1]) for arm in sc.ARMS}
        self.ik_worst = 0.0  # largest IK position residual met (m): large values mean an unreachable target

    def pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Commanded TCP pose (FK of the commanded joints)."""
        return self.env.ik.fk(arm, self.q[arm])

    def action(self) -> np.ndarray:
        return sc.join_state16(self.q["left"], self.g["left"], self.q["right"], self.g["right"])

    def solve(self, arm: str, p, R) -> np.ndarray:
        ik = self.env.ik
        q = ik.solve(arm, p, R, self.q[arm])
        # One step along the Jacobian's null space towards the home posture: DLS alone lets the redundant
        # degree of freedom drift (joints 1 and 3 counter-rotating near the folded poses), which the
        # position servos cannot follow; the TCP pose is unchanged to first order, then re-solved exactly.
        J = ik.jacobian(arm, q)
        null = np.eye(len(q)) - np.linalg.pinv(J, rcond=1e-3) @ J
        q = ik.solve(arm, p, R, q + NULLSPACE_GAIN * null @ (sc.HOME_Q[arm] - q))
        self.ik_worst = max(self.ik_worst, float(ik.last_error[0]))
        return q

    def move(self, text: str, steps: int, **targets) -> Iterator[tuple[str, np.ndarray]]:
        """Move for `steps` control steps. targets: `right=(p, R)`, `left=(p, R)` TCP goals, `g_right=`, `g_left=`
        gripper goals, `q_right=` / `q_left=` joint goals (interpolated in joint space)."""
        steps = max(int(steps), 1)
        plan = {}
        for arm in sc.ARMS:
            if arm in targets:
                p0, R0 = self.pose(arm)
                p1, R1 = targets[arm]
                plan[arm] = ("cart", np.asarray(p0), _quat(R0), np.asarray(p1, float), _quat(R1))
            elif f"q_{arm}" in targets:
                plan[arm] = ("joint", self.q[arm].copy(), np.asarray(targets[f"q_{arm}"], float))
        g0 = dict(self.g)
        for i in range(1, steps + 1):
            s = _ease(i / steps)
            for arm, pl in plan.items():
                if pl[0] == "cart":
                    _, p0, q0, p1, q1 = pl
                    self.q[arm] = self.solve(arm, (1 - s) * p0 + s * p1, _mat(slerp(q0, q1, s)))
                else:
                    self.q[arm] = (1 - s) * pl[1] + s * pl[2]
            for arm in sc.ARMS:
                if f"g_{arm}" in targets:
                    self.g[arm] = (1 - s) * g0[arm] + s * float(targets[f"g_{arm}"])
            yield text, self.action()

    def hold(self, text: str, steps: int) -> Iterator[tuple[str, np.ndarray]]:
        for _ in range(max(int(steps), 0)):
            yield text, self.action()


def run_expert(env, gen) -> Iterator[tuple[str, np.ndarray]]:
    """Drive `env` with an expert generator (helper for tests and the wall-time measurement; no rendering)."""
    for text, a in gen:
        env.step_action(a, render=False)
        yield text, a


# ---------------------------------------------------------------------------------------------------------
# Objects.

# name -> (geom type, size, rgba, mass kg, rest half height, largest half extent, grasp width)
FRUIT_GEOMS = {
    "apple": (mujoco.mjtGeom.mjGEOM_SPHERE, (0.026, 0, 0), (0.85, 0.1, 0.1, 1), 0.08, 0.026, 0.026, 0.052),
    "banana": (mujoco.mjtGeom.mjGEOM_CAPSULE, (0.017, 0.03, 0), (0.95, 0.85, 0.2, 1), 0.07, 0.017, 0.047, 0.034),
    "lime": (mujoco.mjtGeom.mjGEOM_ELLIPSOID, (0.029, 0.022, 0.018), (0.35, 0.8, 0.2, 1), 0.06, 0.018, 0.029, 0.044),
    "kiwi": (mujoco.mjtGeom.mjGEOM_CYLINDER, (0.022, 0.022, 0), (0.45, 0.3, 0.15, 1), 0.07, 0.022, 0.031, 0.044),
}
ELONGATED = {"banana": 2, "lime": 0}  # column of the body rotation along the long axis: grasp across it
BOX_RGBA = {"blue": (0.2, 0.35, 0.9, 1), "pink": (0.95, 0.5, 0.7, 1), "gray": (0.5, 0.5, 0.5, 1)}

BOX_HALF = 0.07  # outer half side
BOX_WALL = 0.008  # wall thickness
BOX_WALL_H = 0.05
BOX_FLOOR_T = 0.006
BOX_SPACING = 0.16  # centre distance of neighbouring boxes in the row
SLOT_OFFSET = 0.032  # two fruits sharing a box go to +-SLOT_OFFSET along the box's x

# Split regions (x of box centres / fruit centres). Disjoint, with margins, by construction.
BOX_X_TRAIN, FRUIT_X_TRAIN = (0.64, 0.69), (0.41, 0.50)
BOX_X_OOD, FRUIT_X_OOD = (0.42, 0.46), (0.61, 0.68)
BOX_JITTER = 0.01
OOD_BOX_X_BELOW, OOD_FRUIT_X_ABOVE = 0.55, 0.555  # is_ood_layout thresholds, between the two regions
FRUIT_Y = (0.08, 0.40)  # |y| range of fruits on each arm's side
FRUIT_MIN_DIST = 0.11
N_FRUITS = 3


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _fruit_quat(name: str, yaw: float) -> list[float]:
    q = np.array(_yaw_quat(yaw))
    if name == "banana":  # capsule axis is its local z: lay it down along the body x
        qy = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, q, qy)
        q = out
    return [float(v) for v in q]


class FruitTask(Task):
    family = "fruit"
    max_points = float(N_FRUITS)
    max_steps = 600

    # ------------------------------------------------------------------ layout
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        box_x, fruit_x = (BOX_X_TRAIN, FRUIT_X_TRAIN) if split == "train" else (BOX_X_OOD, FRUIT_X_OOD)
        n_boxes = int(rng.integers(2, len(vocab.BOX_COLORS) + 1))
        colors = [str(c) for c in rng.permutation(vocab.BOX_COLORS)[:n_boxes]]
        row_x = float(rng.uniform(*box_x))
        ys = (np.arange(n_boxes) - (n_boxes - 1) / 2) * BOX_SPACING
        boxes = []
        for c, y in zip(colors, ys):
            jx, jy = rng.uniform(-BOX_JITTER, BOX_JITTER, size=2)
            boxes.append({"color": c, "pos": [float(np.clip(row_x + jx, *box_x)), float(y + jy)]})

        names = [str(f) for f in rng.permutation(vocab.FRUITS)[:N_FRUITS]]
        # both arms get work: one side gets two fruits, the other one
        sides = ["right", "left"] + [str(rng.choice(["right", "left"]))]
        sides = [str(s) for s in rng.permutation(sides)]
        placed: list[np.ndarray] = []
        fruits = []
        for name, arm in zip(names, sides):
            for _ in range(1000):
                sgn = -1.0 if arm == "right" else 1.0
                xy = np.array([rng.uniform(*fruit_x), sgn * rng.uniform(*FRUIT_Y)])
                if all(np.linalg.norm(xy - o) >= FRUIT_MIN_DIST for o in placed):
                    break
            else:  # pragma: no cover - the regions are far larger than three fruits
                raise RuntimeError("could not place the fruits without overlap")
            placed.append(xy)
            g = FRUIT_GEOMS[name]
            fruits.append(
                {
                    "name": name,
                    "arm": arm,
                    "pos": [float(xy[0]), float(xy[1]), sc.TABLE_TOP_Z + g[4] + 0.001],
                    "yaw": float(rng.uniform(-math.pi / 2, math.pi / 2)),
                    "rest_half_extent": g[5],
                }
            )
        # destination boxes: at most two fruits per box (two slots along the box's x)
        while True:
            dest = [str(rng.choice(colors)) for _ in fruits]
            if all(dest.count(c) <= 2 for c in colors):
                break
        for f, c in zip(fruits, dest):
            f["box"] = c
        for c in colors:
            mine = [f for f in fruits if f["box"] == c]
            offs = [0.0] if len(mine) == 1 else [-SLOT_OFFSET, SLOT_OFFSET]
            for f, o in zip(mine, offs):
                f["slot"] = [o, 0.0]
        fruits = [fruits[i] for i in rng.permutation(len(fruits))]  # the sorting order
        params = {
            "fruits": fruits,
            "boxes": boxes,
            "box_inner_half": [BOX_HALF - BOX_WALL, BOX_HALF - BOX_WALL],
            "box_floor": BOX_FLOOR_T,
        }
        return Layout(family=self.family, split=split, seed=int(rng.integers(2**31)), params=params)

    @staticmethod
    def is_ood_layout(layout: Layout) -> bool:
        """True when any box stands in the near (ood) row or any fruit lies in the far (ood) region."""
        p = layout.params
        return any(b["pos"][0] < OOD_BOX_X_BELOW for b in p["boxes"]) or any(
            f["pos"][0] > OOD_FRUIT_X_ABOVE for f in p["fruits"]
        )

    def task_text(self, layout: Layout) -> str:
        parts = [f"the {f['name']} in the {f['box']} box" for f in layout.params["fruits"]]
        return f"{vocab.TASK_TEXT['fruit']}: " + ", ".join(parts)

    def subtasks(self, layout: Layout) -> list[str]:
        out = []
        for f in layout.params["fruits"]:
            out += [vocab.fruit_pick(f["name"], f["arm"]), vocab.fruit_place(f["name"], f["box"])]
        return out

    # ------------------------------------------------------------------ scene
    def add_objects(self, spec: mujoco.MjSpec, layout: Layout) -> None:
        wb = spec.worldbody
        for b in layout.params["boxes"]:
            body = wb.add_body(name=scoring.box_body(b["color"]), pos=[b["pos"][0], b["pos"][1], sc.TABLE_TOP_Z])
            rgba = BOX_RGBA[b["color"]]
            body.add_geom(
                name=f"box_{b['color']}_floor",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[BOX_HALF, BOX_HALF, BOX_FLOOR_T / 2],
                pos=[0, 0, BOX_FLOOR_T / 2],
                rgba=rgba,
            )
            h = BOX_FLOOR_T + BOX_WALL_H / 2
            c = BOX_HALF - BOX_WALL / 2
            for k, (px, py, sx, sy) in enumerate(
                [(c, 0, BOX_WALL / 2, BOX_HALF), (-c, 0, BOX_WALL / 2, BOX_HALF),
                 (0, c, BOX_HALF, BOX_WALL / 2), (0, -c, BOX_HALF, BOX_WALL / 2)]
            ):  # fmt: skip
                body.add_geom(
                    name=f"box_{b['color']}_wall{k}",
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[sx, sy, BOX_WALL_H / 2],
                    pos=[px, py, h],
                    rgba=rgba,
                )
        for f in layout.params["fruits"]:
            gtype, size, rgba, mass, *_ = FRUIT_GEOMS[f["name"]]
            body = wb.add_body(name=scoring.fruit_body(f["name"]), pos=f["pos"], quat=_fruit_quat(f["name"], f["yaw"]))
            body.add_freejoint(name=f"{scoring.fruit_body(f['name'])}_free")
            body.add_geom(
                name=f"{scoring.fruit_body(f['name'])}_geom",
                type=gtype,
                size=list(size),
                rgba=list(rgba),
                mass=mass,
                # torsional friction: a pinched fruit must not spin about the finger axis; rolling friction: a
                # sphere or a capsule released in a box must not roll on forever
                condim=6,
                friction=[1.0, 0.01, 0.006],
            )

    # ------------------------------------------------------------------ scoring
    def progress(self, env, layout: Layout) -> float:
        return scoring.fruit_points(env.model, env.data, layout)

    # ------------------------------------------------------------------ expert
    def expert(self, env, layout: Layout, rng: np.random.Generator) -> Iterator[tuple[str, np.ndarray]]:
        m = Motion(env)
        idle_home: dict[str, bool] = {arm: True for arm in sc.ARMS}
        boxes = {b["color"]: b for b in layout.params["boxes"]}
        for f in layout.params["fruits"]:
            arm, other = f["arm"], ("left" if f["arm"] == "right" else "right")
            name = f["name"]
            g = FRUIT_GEOMS[name]
            pick = vocab.fruit_pick(name, arm)
            place = vocab.fruit_place(name, f["box"])
            # where the fruit really is now (it may have been nudged), from physics
            fp, fR = env.body_pose(scoring.fruit_body(name))
            if name in ELONGATED:
                u = np.cross([0.0, 0.0, 1.0], fR[:, ELONGATED[name]])  # across the long axis
            else:
                u = np.array([0.0, 1.0, 0.0])
            z_grip = max(fp[2], sc.TABLE_TOP_Z + 0.021)  # fingertips (1.9 cm below the TCP) clear the table
            above = np.array([fp[0], fp[1], z_grip + 0.10])
            R_grip = choose_grip(m, arm, above, u)
            back = {}
            if not idle_home[other]:  # send the other arm home while this one approaches
                back = {"q_" + other: sc.HOME_Q[other]}
                idle_home[other] = True
            jitter = rng.uniform(-0.004, 0.004, size=2)
            grasp = np.array([fp[0] + jitter[0], fp[1] + jitter[1], z_grip])
            open_g = min(1.0, g[6] / (2 * 0.04) + 0.35)
            yield from m.move(pick, 26, **{arm: (above, R_grip), f"g_{arm}": open_g}, **back)
            yield from m.move(pick, 16, **{arm: (grasp, R_grip)})
            yield from m.hold(pick, 5)
            yield from m.move(pick, 10, **{f"g_{arm}": 0.0})
            yield from m.hold(pick, 4)
            lift = grasp + np.array([0.0, 0.0, 0.11])
            yield from m.move(pick, 15, **{arm: (lift, R_grip)})
            # place: over the slot, axis of the box x across the fingers (elongated fruits lie along the box y)
            b = boxes[f["box"]]
            bx, by = b["pos"][0] + f["slot"][0], b["pos"][1] + f["slot"][1]
            tcp_p, _ = env.tcp_pose(arm)
            cp, _ = env.body_pose(scoring.fruit_body(name))
            hang = tcp_p[2] - cp[2]  # fruit centre below the TCP after the lift
            z_rel = sc.TABLE_TOP_Z + BOX_FLOOR_T + g[4] + 0.010 + hang
            R_place = choose_grip(m, arm, np.array([bx, by, z_rel + 0.08]), [1.0, 0.0, 0.0])
            yield from m.move(place, 26, **{arm: (np.array([bx, by, z_rel + 0.08]), R_place)})
            yield from m.move(place, 12, **{arm: (np.array([bx, by, z_rel]), R_place)})
            yield from m.hold(place, 3)
            yield from m.move(place, 8, **{f"g_{arm}": open_g})
            yield from m.move(place, 10, **{arm: (np.array([bx, by, z_rel + 0.10]), R_place)})
            idle_home[arm] = False
        # let the last fruit settle and bring the arms home (still the last place subtask)
        back = {"q_" + arm: sc.HOME_Q[arm] for arm in sc.ARMS if not idle_home[arm]}
        yield from m.move(place, 15, **back)
