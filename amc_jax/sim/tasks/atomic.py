"""Atomic-motion episodes for the vision-free grounding stage (paper Sec. "Vision-Free Atomic Grounding").

Each episode starts from a random pose near home; one arm or both move their TCP along a signed base-frame axis or
rotate about it (spatial rotation about the TCP point), or execute a compatible pair of such atoms at once
(`amc_jax.atoms.compatible`); an arm without a command holds; some episodes hold both arms. The prompt is the
templated atomic prompt (`amc_jax.atoms.atom_prompt`), recorded as the subtask text of the single segment.

Speeds sit well above the FK label gate (SPEC section 2: 0.02 m/s, 0.075 rad/s): 0.06-0.10 m/s and 0.3-0.5 rad/s,
for 55-75 steps (1.8-2.5 s), so every 50-step horizon inside the motion is labeled with the commanded atom(s); the
two atoms of a pair score equally under the gate (a same-kind pair splits the speed; a translation+rotation pair
moves at 0.08-0.10 m/s and 3.75x that in rad/s), so it is labeled dual.
Layouts are planned with IK at sampling time and resampled when the path would leave the workspace or the joint
limits, so the commanded motion is reachable.

Splits: the start pose perturbs each arm's home joints by u ~ U(-0.15, 0.15) rad (train); OOD layouts swing joint 1
further, |u_1| in [0.22, 0.32] rad, a region the train split never draws.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator

import numpy as np

from amc_jax import atoms
from amc_jax.sim import scene as sc
from amc_jax.sim.control import ArmIK
from amc_jax.sim.control import rotation_exp
from amc_jax.sim.control import rotation_log
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task

TRAIN_JOINT_NOISE = 0.15
OOD_J1 = (0.22, 0.32)
OOD_J1_THRESHOLD = 0.185  # between the train bound and the OOD lower bound
LIN_SPEED = (0.06, 0.10)  # m/s
ANG_SPEED = (0.3, 0.5)  # rad/s
# SPEC section 2 gate normalizers. A dual label needs both atoms to score about equally in every block (softmax at
# temperature 0.10 over top-2 scores), so a translation+rotation pair moves at lin / GATE_LIN == ang / GATE_ANG.
GATE_LIN, GATE_ANG = 0.02, 0.075
MIXED_LIN_SPEED = (0.08, 0.10)  # -> rotation 0.30-0.375 rad/s
STEPS = (55, 75)
RAMP_STEPS = 4  # velocity ramps up linearly over the first steps (keeps the position servos from overshooting)
HOLD_STEPS = 60
TAIL_STEPS = 5  # the expert holds the final target this long so the servos catch up (progress reaches ~1)
# TCP workspace in the base frame (keeps fingers off the table and the arms apart).
WORKSPACE_X = (0.32, 0.78)
WORKSPACE_Z = (sc.TABLE_TOP_Z + 0.08, sc.TABLE_TOP_Z + 0.55)
WORKSPACE_Y = {"right": (-0.62, -0.02), "left": (0.02, 0.62)}
SUCCESS_FRACTION = 0.95  # of the commanded displacement (the position servos lag the last target slightly)
MAX_IK_POS_ERR = 2e-3
MAX_IK_ROT_ERR = 2e-2

# Episode kinds and their probabilities: which arms move and whether an arm runs a compatible pair.
MODES = ("single", "single_pair", "both", "both_pair", "hold")
MODE_P = (0.35, 0.15, 0.25, 0.15, 0.10)


@functools.lru_cache(maxsize=1)
def _robot_ik() -> ArmIK:
    """IK on the robot-only scene (layout sampling needs FK before any SimEnv exists)."""
    model, info = sc.build_scene(None, None)
    return ArmIK(model, info)


def arm_prompt(arm: str, arm_atoms: list[int]) -> str:
    """Prompt for one arm: one atom, or a compatible pair joined right after left as atom_prompt joins arms."""
    return " and ".join(atoms.atom_prompt({arm: k}) for k in arm_atoms)


def episode_prompt(commands: dict[str, list[int]]) -> str:
    """Full atomic prompt, right arm first (WORKSPACE arm order); hold arms named only in all-hold episodes."""
    parts = [arm_prompt(arm, commands[arm]) for arm in atoms.ARMS if commands.get(arm)]
    if not parts:
        return atoms.atom_prompt({arm: atoms.HOLD for arm in atoms.ARMS})
    return " and ".join(parts)


def command_velocity(arm_atoms: list[int], lin_speed: float, ang_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """(linear velocity (3,), spatial angular velocity (3,)) of a command; a pair of the same kind splits speed."""
    v, w = np.zeros(3), np.zeros(3)
    comps = [atoms.SIGNED_COMPONENTS[k] for k in arm_atoms]
    n_lin = sum(1 for kind, _, _ in comps if kind == 0)
    n_ang = len(comps) - n_lin
    for kind, axis, sign in comps:
        if kind == 0:
            v[axis] += sign * lin_speed / np.sqrt(n_lin)
        else:
            w[axis] += sign * ang_speed / np.sqrt(n_ang)
    return v, w


def _mixed_pair(arm_atoms: list[int]) -> bool:
    """A pair of one translation and one rotation atom."""
    return len(arm_atoms) == 2 and len({atoms.SIGNED_COMPONENTS[k][0] for k in arm_atoms}) == 2


def _elapsed(t: int) -> float:
    """Seconds of full-speed motion after t control steps with the linear velocity ramp."""
    dt = 1.0 / sc.CONTROL_HZ
    if t <= RAMP_STEPS:
        return 0.5 * t * t / RAMP_STEPS * dt
    return (0.5 * RAMP_STEPS + (t - RAMP_STEPS)) * dt


def plan_arm(ik: ArmIK, arm: str, q0: np.ndarray, v: np.ndarray, w: np.ndarray, steps: int) -> tuple[np.ndarray, bool]:
    """Joint targets (steps, 7) moving the TCP at (v, w) from q0; ok = reachable within tolerance and workspace."""
    p0, R0 = ik.fk(arm, q0)
    q = np.asarray(q0, dtype=np.float64)
    out = np.empty((steps, len(q)))
    ok = True
    for t in range(1, steps + 1):
        s = _elapsed(t)
        p = p0 + v * s
        R = rotation_exp(w * s) @ R0
        q = ik.solve(arm, p, R, q, max_iters=30)
        perr, rerr = ik.last_error
        inside = (
            WORKSPACE_X[0] <= p[0] <= WORKSPACE_X[1]
            and WORKSPACE_Y[arm][0] <= p[1] <= WORKSPACE_Y[arm][1]
            and WORKSPACE_Z[0] <= p[2] <= WORKSPACE_Z[1]
        )
        if perr > MAX_IK_POS_ERR or rerr > MAX_IK_ROT_ERR or not inside:
            ok = False
        out[t - 1] = q
    return out, ok


class AtomicTask(Task):
    family = "atomic"
    max_points = 1.0
    max_steps = max(STEPS[1] + TAIL_STEPS, HOLD_STEPS) + 30

    def __init__(self, *, max_tries: int = 50, mixed_pairs: bool = False):
        self.max_tries = max_tries
        # Translation+rotation pairs are compatible, but the SPEC dual gate needs both scores within a few percent
        # in every block, and the translation tracks its target a few percent behind the rotation, so such
        # episodes come out labeled single for part of the motion; off by default.
        self.mixed_pairs = mixed_pairs

    # -------------------------------------------------------------- layout
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        seed = int(rng.integers(0, 2**31 - 1))
        ik = _robot_ik()
        for _ in range(self.max_tries):
            start = {}
            for arm in sc.ARMS:
                dq = rng.uniform(-TRAIN_JOINT_NOISE, TRAIN_JOINT_NOISE, size=sc.NUM_ARM_JOINTS)
                if split == "ood":
                    dq[0] = rng.choice([-1.0, 1.0]) * rng.uniform(*OOD_J1)
                ids = ik.info.arms[arm]
                q = np.clip(sc.HOME_Q[arm] + dq, ids.joint_range[:, 0] + 0.05, ids.joint_range[:, 1] - 0.05)
                start[arm] = q
            mode = str(rng.choice(MODES, p=MODE_P))
            commands = self._sample_commands(rng, mode)
            steps = HOLD_STEPS if mode == "hold" else int(rng.integers(STEPS[0], STEPS[1] + 1))
            lin = float(rng.uniform(*LIN_SPEED))
            ang = float(rng.uniform(*ANG_SPEED))
            if any(_mixed_pair(ks) for ks in commands.values()):
                lin = float(rng.uniform(*MIXED_LIN_SPEED))
                ang = lin * GATE_ANG / GATE_LIN
            ok = True
            for arm, ks in commands.items():
                v, w = command_velocity(ks, lin, ang)
                _, ok_arm = plan_arm(ik, arm, start[arm], v, w, steps)
                ok &= ok_arm
                if not ok:
                    break
            if ok:
                break
        else:
            raise RuntimeError(f"AtomicTask: no reachable atomic command in {self.max_tries} tries")
        grip = {arm: float(rng.choice([1.0, 1.0, 0.5, 0.0])) for arm in sc.ARMS}
        params = {
            "mode": mode,
            "commands": {arm: [int(k) for k in ks] for arm, ks in commands.items()},
            "start_q": {arm: start[arm].tolist() for arm in sc.ARMS},
            "gripper": grip,
            "steps": steps,
            "lin_speed": lin,
            "ang_speed": ang,
            "prompt": episode_prompt(commands),
        }
        return Layout(family=self.family, split=split, seed=seed, params=params)

    def _sample_commands(self, rng: np.random.Generator, mode: str) -> dict[str, list[int]]:
        def one():
            return [int(rng.integers(0, atoms.HOLD))]

        def pair():
            while True:
                a, b = (int(x) for x in rng.integers(0, atoms.HOLD, size=2))
                if atoms.compatible(a, b) and (self.mixed_pairs or not _mixed_pair([a, b])):
                    return sorted([a, b])

        if mode == "hold":
            return {}
        if mode == "single":
            return {str(rng.choice(sc.ARMS)): one()}
        if mode == "single_pair":
            return {str(rng.choice(sc.ARMS)): pair()}
        if mode == "both":
            return {arm: one() for arm in sc.ARMS}
        if mode == "both_pair":
            which = int(rng.integers(0, 3))  # 0: right pair, 1: left pair, 2: both pairs
            return {
                "right": pair() if which in (0, 2) else one(),
                "left": pair() if which in (1, 2) else one(),
            }
        raise ValueError(f"unknown atomic mode {mode!r}")

    def classify_split(self, layout: Layout) -> str:
        dq1 = [abs(layout.params["start_q"][arm][0] - sc.HOME_Q[arm][0]) for arm in sc.ARMS]
        return "ood" if max(dq1) > OOD_J1_THRESHOLD else "train"

    def initial_qpos(self, robot_q: np.ndarray, layout: Layout) -> np.ndarray:
        sq, g = layout.params["start_q"], layout.params["gripper"]
        return sc.join_state16(sq["left"], g["left"], sq["right"], g["right"])

    def task_text(self, layout: Layout) -> str:
        return super().task_text(layout)

    # -------------------------------------------------------------- expert / progress
    def expert(self, env, layout: Layout, rng: np.random.Generator) -> Iterator[tuple[str, np.ndarray]]:
        p = layout.params
        steps = int(p["steps"])
        start = {arm: np.asarray(p["start_q"][arm], dtype=np.float64) for arm in sc.ARMS}
        plans = {}
        for arm, ks in p["commands"].items():
            v, w = command_velocity(ks, p["lin_speed"], p["ang_speed"])
            plans[arm], _ = plan_arm(env.ik, arm, start[arm], v, w, steps)
        text = p["prompt"]
        g = p["gripper"]
        tail = TAIL_STEPS if plans else 0
        for t in range(steps + tail):
            q = {arm: plans[arm][min(t, steps - 1)] if arm in plans else start[arm] for arm in sc.ARMS}
            yield text, sc.join_state16(q["left"], g["left"], q["right"], g["right"])

    def commanded_displacement(self, layout: Layout) -> dict[str, list[tuple[int, float]]]:
        """{arm: [(atom, commanded magnitude along its signed axis (m or rad))]} over the whole episode."""
        p = layout.params
        s = _elapsed(int(p["steps"]))
        out = {}
        for arm, ks in p["commands"].items():
            v, w = command_velocity(ks, p["lin_speed"], p["ang_speed"])
            out[arm] = []
            for k in ks:
                kind, axis, sign = atoms.SIGNED_COMPONENTS[k]
                out[arm].append((k, float(sign * (v if kind == 0 else w)[axis] * s)))
        return out

    def displacement(self, env, layout: Layout, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(TCP translation (3,), spatial rotation log (3,)) of `arm` since the layout's start pose."""
        p0, R0 = env.ik.fk(arm, np.asarray(layout.params["start_q"][arm]))
        p, R = env.tcp_pose(arm)
        return p - p0, rotation_log(R @ R0.T)

    def success(self, env, layout: Layout) -> bool:
        return self.progress(env, layout) >= SUCCESS_FRACTION

    def progress(self, env, layout: Layout) -> float:
        """Fraction of the commanded displacement achieved (mean over commanded components); hold episodes: the
        fraction of the hold elapsed while both TCPs stay within 1 cm / 2 deg of their start."""
        cmd = self.commanded_displacement(layout)
        if not cmd:
            for arm in sc.ARMS:
                dp, dr = self.displacement(env, layout, arm)
                if np.linalg.norm(dp) > 0.01 or np.linalg.norm(dr) > np.deg2rad(2.0):
                    return 0.0
            return float(min(1.0, env.steps / int(layout.params["steps"])))
        fracs = []
        for arm, comps in cmd.items():
            dp, dr = self.displacement(env, layout, arm)
            for k, mag in comps:
                kind, axis, sign = atoms.SIGNED_COMPONENTS[k]
                achieved = sign * (dp if kind == 0 else dr)[axis]
                fracs.append(float(np.clip(achieved / mag, 0.0, 1.0)))
        return float(np.mean(fracs))
