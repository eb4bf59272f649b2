"""Atomic-motion episodes for the vision-free grounding stage (paper Sec. "Vision-Free Atomic Grounding").

Each episode moves one arm's TCP or both along a signed base-frame axis or rotates it about one (spatial rotation
about the TCP point), or runs a compatible pair of such atoms at once (`amc_jax.atoms.compatible`: any two distinct
motion atoms that are not opposite); an arm without a command holds; some episodes hold both arms. The prompt is
the templated atomic prompt (`amc_jax.atoms.atom_prompt`), recorded as the subtask text of the single segment.

What runs where:
  commands  the generator numbers its episodes and `AtomicTask.for_episode(i)` takes episode i's cell from the
            balanced schedule (`atomic_schedule`: every atom of both arms and every compatible dual in equal
            counts); a task without an episode number (closed-loop evaluation, `SimEnv.make("atomic", seed)`)
            draws a random mode (MODES / MODE_P) instead;
  start     each arm's start TCP is drawn uniformly over the reachable workspace box (shrunk by the commanded
            displacement, so the whole path stays inside) with a random yaw and wrist tilt, and solved by IK;
  scene     half the episodes start among the objects of a task family (fruit, plug or vase, a layout of that
            family's own sampler, same split), an arm hovering above one of the objects where one lies on its side,
            so an atomic prompt meets scenes that suggest other motions. Paths (both arms together) are checked
            kinematically against the other arm, the table and the objects with a 1 cm margin
            (`amc_jax.sim.clearance`).

Speeds sit above the FK label gate (SPEC section 2: 0.02 m/s, 0.075 rad/s): singles and same-kind pairs
0.06-0.10 m/s and 0.3-0.5 rad/s (a same-kind pair splits the speed over its two axes), for 55-75 steps
(1.8-2.5 s), so every 50-step horizon inside the motion is labeled with the commanded atom(s). A translation +
rotation pair moves at lin / GATE_LIN == ang / GATE_ANG so that both atoms score equally, at 0.046-0.052 m/s
(2.3-2.6x the gate): the gate's top-2 softmax (temperature 0.10) turns an absolute score gap d into p1 = 1 /
(1 + e^{-d / 0.1}), so a few percent of tracking difference between translation and rotation is a gap of 0.1 (a
single label) at 4x the gate but below the 0.06 that keeps p1 under 0.65 at 2.3x. Layouts are planned with IK at
sampling time and resampled when a path would leave the workspace, the joint limits or the clearance.

Splits: the start wrist tilt (angle between the TCP z axis and straight down) is at most TILT_TRAIN for both arms
in the train split; an OOD layout tilts one arm by TILT_OOD, a region the train split never draws.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator

import mujoco
import numpy as np

from amc_jax import atoms
from amc_jax.sim import scene as sc
from amc_jax.sim.clearance import Clearance
from amc_jax.sim.control import ArmIK
from amc_jax.sim.control import rotation_exp
from amc_jax.sim.control import rotation_log
from amc_jax.sim.tasks import atomic_schedule as schedule
from amc_jax.sim.tasks import make_task
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task

LIN_SPEED = (0.06, 0.10)  # m/s
ANG_SPEED = (0.3, 0.5)  # rad/s
# SPEC section 2 gate normalizers. A dual label needs both atoms to score about equally in every block (softmax at
# temperature 0.10 over top-2 scores), so a translation+rotation pair moves at lin / GATE_LIN == ang / GATE_ANG.
GATE_LIN, GATE_ANG = 0.02, 0.075
MIXED_LIN_SPEED = (0.046, 0.052)  # -> rotation 0.17-0.195 rad/s
STEPS = (55, 75)
RAMP_STEPS = 4  # velocity ramps up linearly over the first steps (keeps the position servos from overshooting)
HOLD_STEPS = 60
TAIL_STEPS = 5  # the expert holds the final target this long so the servos catch up (progress reaches ~1)
# TCP workspace in the base frame (keeps fingers off the table and the arms apart).
WORKSPACE_X = (0.32, 0.78)
WORKSPACE_Z = (sc.TABLE_TOP_Z + 0.08, sc.TABLE_TOP_Z + 0.55)
WORKSPACE_Y = {"right": (-0.62, -0.02), "left": (0.02, 0.62)}
# Start orientation: HOME_R turned by a yaw about z, then tilted about a random horizontal axis.
START_YAW = 0.7  # rad, |yaw| bound
TILT_TRAIN = (0.0, 0.30)  # rad
TILT_OOD = (0.45, 0.60)  # rad, one arm of an OOD layout
TILT_SPLIT = 0.375  # classify_split threshold, between the two regions
HOVER = (0.06, 0.18)  # m above an object geom's bounding sphere: a scene start hovers over an object
SCENE_FAMILIES = ("fruit", "plug", "vase")
SCENE_P = 0.5  # random layouts: probability of starting among a task family's objects
ANCHOR_TRIES = 0.5  # fraction of the tries that start scene arms above an object (the rest anywhere)
CLEARANCE_STRIDE = 5  # path steps between clearance checks
SUCCESS_FRACTION = 0.95  # of the commanded displacement (the position servos lag the last target slightly)
MAX_IK_POS_ERR = 2e-3
MAX_IK_ROT_ERR = 2e-2
START_IK_POS_ERR, START_IK_ROT_ERR = 1e-3, 1e-2
JOINT_MARGIN = 0.05  # rad kept from every joint limit at the start

# Episode kinds of random layouts and their probabilities: which arms move and whether an arm runs a pair.
MODES = ("single", "single_pair", "both", "both_pair", "hold")
MODE_P = (0.35, 0.15, 0.25, 0.15, 0.10)


@functools.lru_cache(maxsize=1)
def _robot_scene() -> tuple[ArmIK, Clearance]:
    """IK and clearance on the robot-only scene (layout sampling needs FK before any SimEnv exists)."""
    model, info = sc.build_scene(None, None)
    return ArmIK(model, info), Clearance(model, info)


def _robot_ik() -> ArmIK:
    return _robot_scene()[0]


def arm_prompt(arm: str, arm_atoms: list[int]) -> str:
    """Prompt for one arm: one atom, or a compatible pair joined right after left as atom_prompt joins arms."""
    return " and ".join(atoms.atom_prompt({arm: k}) for k in arm_atoms)


def episode_prompt(commands: dict[str, list[int]]) -> str:
    """Full atomic prompt, right arm first (WORKSPACE arm order); hold arms named only in all-hold episodes."""
    parts = [arm_prompt(arm, commands[arm]) for arm in atoms.ARMS if commands.get(arm)]
    if not parts:
        return atoms.atom_prompt({arm: atoms.HOLD for arm in atoms.ARMS})
    return " and ".join(parts)


def episode_mode(commands: dict[str, list[int]]) -> str:
    """The MODES name of a command set: how many arms move and whether one of them runs a pair."""
    moving = [ks for ks in commands.values() if ks]
    if not moving:
        return "hold"
    pair = any(len(ks) == 2 for ks in moving)
    return ("both" if len(moving) == 2 else "single") + ("_pair" if pair else "")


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
    return schedule.is_mixed(arm_atoms)


def _elapsed(t: int) -> float:
    """Seconds of full-speed motion after t control steps with the linear velocity ramp."""
    dt = 1.0 / sc.CONTROL_HZ
    if t <= RAMP_STEPS:
        return 0.5 * t * t / RAMP_STEPS * dt
    return (0.5 * RAMP_STEPS + (t - RAMP_STEPS)) * dt


def _inside(arm: str, p: np.ndarray) -> bool:
    return bool(
        WORKSPACE_X[0] <= p[0] <= WORKSPACE_X[1]
        and WORKSPACE_Y[arm][0] <= p[1] <= WORKSPACE_Y[arm][1]
        and WORKSPACE_Z[0] <= p[2] <= WORKSPACE_Z[1]
    )


def plan_arm(
    ik: ArmIK, arm: str, q0: np.ndarray, v: np.ndarray, w: np.ndarray, steps: int, *, stop_on_failure: bool = False
) -> tuple[np.ndarray, bool]:
    """Joint targets (steps, 7) moving the TCP at (v, w) from q0; ok = reachable within tolerance and workspace.
    stop_on_failure: return (the path so far, False) at the first step that fails (layout sampling)."""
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
        out[t - 1] = q
        if perr > MAX_IK_POS_ERR or rerr > MAX_IK_ROT_ERR or not _inside(arm, p):
            ok = False
            if stop_on_failure:
                return out[:t], False
    return out, ok


def tilt(R: np.ndarray) -> float:
    """Angle (rad) between the TCP z axis (link7's z, the approach direction) and straight down."""
    return float(np.arccos(np.clip(-R[2, 2], -1.0, 1.0)))


def start_rotation(rng: np.random.Generator, tilt_range: tuple[float, float]) -> np.ndarray:
    """HOME_R turned by yaw ~ U(-START_YAW, START_YAW) about z, then tilted by U(tilt_range) about a random
    horizontal axis (so `tilt` of the result is exactly the drawn tilt)."""
    yaw = rng.uniform(-START_YAW, START_YAW)
    th, phi = rng.uniform(*tilt_range), rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    return rotation_exp(th * axis) @ rotation_exp(np.array([0.0, 0.0, yaw])) @ sc.HOME_R


def _start_box(arm: str, disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TCP start box whose translation by disp stays inside the workspace (lo > hi on some axis: impossible)."""
    lo = np.array([WORKSPACE_X[0], WORKSPACE_Y[arm][0], WORKSPACE_Z[0]])
    hi = np.array([WORKSPACE_X[1], WORKSPACE_Y[arm][1], WORKSPACE_Z[1]])
    return lo - np.minimum(disp, 0.0), hi - np.maximum(disp, 0.0)


def scene_anchors(model: mujoco.MjModel) -> np.ndarray:
    """(n, 3) points above the task objects of a compiled scene: each colliding object geom's centre, raised to the
    top of its bounding sphere (geoms of the robot, the table and the floor excluded)."""
    robot_and_world = {"world", "table", "base"}
    roots = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in robot_and_world}
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    out = []
    for g in range(model.ngeom):
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        b = int(model.geom_bodyid[g])
        top = b
        while model.body_parentid[top] > 0:
            top = int(model.body_parentid[top])
        if b == 0 or top in roots:
            continue
        p = data.geom_xpos[g].copy()
        p[2] += model.geom_rbound[g]
        out.append(p)
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


class AtomicTask(Task):
    family = "atomic"
    max_points = 1.0
    max_steps = max(STEPS[1] + TAIL_STEPS, HOLD_STEPS) + 30

    def __init__(self, *, max_tries: int = 100, mixed_pairs: bool = True, episode_index: int | None = None):
        self.max_tries = max_tries
        # Translation+rotation pairs are compatible (SPEC section 2); False restricts pairs to two translations or
        # two rotations, which the dual gate labels at any speed (the option the earlier generator defaulted to).
        self.mixed_pairs = mixed_pairs
        if episode_index is not None and episode_index < 0:
            raise ValueError(f"episode_index must be >= 0, got {episode_index}")
        self.episode_index = episode_index

    def for_episode(self, index: int) -> AtomicTask:
        """The task generating the index-th atomic episode of a dataset: its commands and scene come from the
        balanced schedule (`atomic_schedule`), its start poses from the seed."""
        return AtomicTask(max_tries=self.max_tries, mixed_pairs=self.mixed_pairs, episode_index=int(index))

    # -------------------------------------------------------------- layout
    def sample_layout(self, rng: np.random.Generator, split: str) -> Layout:
        seed = int(rng.integers(0, 2**31 - 1))
        ik, clear = _robot_scene()
        scene = self._sample_scene(rng, split)
        anchors = np.zeros((0, 3))
        if scene is not None:
            task = _family_task(scene["family"])
            model, info = sc.build_scene(task, _scene_layout(scene))
            clear = Clearance(model, info)
            anchors = scene_anchors(model)
        ood_arm = str(rng.choice(sc.ARMS)) if split == "ood" else None
        for attempt in range(self.max_tries):
            if self.episode_index is None:
                mode = str(rng.choice(MODES, p=MODE_P))
                commands = self._sample_commands(rng, mode)
            else:
                commands = schedule.episode_commands(self.episode_index, mixed_pairs=self.mixed_pairs)
                mode = episode_mode(commands)
            steps = HOLD_STEPS if mode == "hold" else int(rng.integers(STEPS[0], STEPS[1] + 1))
            lin = float(rng.uniform(*LIN_SPEED))
            ang = float(rng.uniform(*ANG_SPEED))
            if any(_mixed_pair(ks) for ks in commands.values()):
                lin = float(rng.uniform(*MIXED_LIN_SPEED))
                ang = lin * GATE_ANG / GATE_LIN
            grip = {arm: float(rng.choice([1.0, 1.0, 0.5, 0.0])) for arm in sc.ARMS}
            use_anchor = attempt < ANCHOR_TRIES * self.max_tries
            vel = {arm: command_velocity(commands.get(arm, []), lin, ang) for arm in sc.ARMS}
            start = {
                arm: self._sample_start(rng, ik, arm, vel[arm][0] * _elapsed(steps),
                                        TILT_OOD if arm == ood_arm else TILT_TRAIN, anchors if use_anchor else None)
                for arm in sc.ARMS
            }  # fmt: skip
            ok = all(q is not None for q in start.values())  # cheap IK first, the path plans only when both exist
            paths = {}
            for arm in sc.ARMS:
                if not ok:
                    break
                if commands.get(arm):
                    paths[arm], ok = plan_arm(ik, arm, start[arm], *vel[arm], steps, stop_on_failure=True)
                else:
                    paths[arm] = np.repeat(start[arm][None], steps, axis=0)
            if ok:
                clear.set_pose(start, grip)
                ok = clear.path_clear(paths, grip, stride=CLEARANCE_STRIDE)
            if ok:
                break
        else:
            raise RuntimeError(f"AtomicTask: no reachable atomic command in {self.max_tries} tries")
        params = {
            "mode": mode,
            "commands": {arm: [int(k) for k in ks] for arm, ks in commands.items()},
            "start_q": {arm: start[arm].tolist() for arm in sc.ARMS},
            "gripper": grip,
            "steps": steps,
            "lin_speed": lin,
            "ang_speed": ang,
            "prompt": episode_prompt(commands),
            "scene": scene,
            "episode_index": self.episode_index,
        }
        return Layout(family=self.family, split=split, seed=seed, params=params)

    def _sample_scene(self, rng: np.random.Generator, split: str) -> dict | None:
        """The task-family layout this episode starts among (JSON dict of a `Layout`), or None."""
        if self.episode_index is not None:
            fam = schedule.episode_scene(self.episode_index)
        else:
            fam = str(rng.choice(SCENE_FAMILIES)) if rng.random() < SCENE_P else None
        if fam is None:
            return None
        lay = _family_task(fam).sample_layout(rng, split)
        return {"family": lay.family, "split": lay.split, "seed": lay.seed, "params": lay.params}

    @staticmethod
    def _sample_start(rng, ik: ArmIK, arm: str, disp: np.ndarray, tilt_range, anchors) -> np.ndarray | None:
        """Joints (7,) of a start pose whose TCP path (translation disp) stays in the workspace, or None."""
        lo, hi = _start_box(arm, disp)
        if np.any(lo > hi):
            return None
        p = rng.uniform(lo, hi)
        if anchors is not None and len(anchors):
            near = [a for a in anchors if WORKSPACE_Y[arm][0] <= a[1] <= WORKSPACE_Y[arm][1]]
            if near:
                a = near[int(rng.integers(len(near)))]
                p = np.array([a[0], a[1], a[2] + rng.uniform(*HOVER)])
                if np.any(p < lo) or np.any(p > hi):
                    return None
        R = start_rotation(rng, tilt_range)
        ids = ik.info.arms[arm]
        q = ik.solve(arm, p, R, sc.HOME_Q[arm], max_iters=200)
        perr, rerr = ik.last_error
        inner = (q > ids.joint_range[:, 0] + JOINT_MARGIN) & (q < ids.joint_range[:, 1] - JOINT_MARGIN)
        if perr > START_IK_POS_ERR or rerr > START_IK_ROT_ERR or not inner.all():
            return None
        return q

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
        ik = _robot_ik()
        tilts = [tilt(ik.fk(arm, np.asarray(layout.params["start_q"][arm]))[1]) for arm in sc.ARMS]
        return "ood" if max(tilts) > TILT_SPLIT else "train"

    def add_objects(self, spec: mujoco.MjSpec, layout: Layout) -> None:
        scene = layout.params.get("scene")
        if scene:
            _family_task(scene["family"]).add_objects(spec, _scene_layout(scene))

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


@functools.cache
def _family_task(name: str) -> Task:
    if name not in SCENE_FAMILIES:
        raise ValueError(f"atomic scene family must be one of {SCENE_FAMILIES}, got {name!r}")
    return make_task(name)


def _scene_layout(scene: dict) -> Layout:
    """The task-family layout stored in an atomic layout's params["scene"]."""
    return Layout(family=scene["family"], split=scene["split"], seed=int(scene["seed"]), params=scene["params"])
