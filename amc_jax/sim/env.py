"""The simulation environment: one task layout, 30 Hz position control, 120 Hz wrench, three cameras.

Used by the scripted experts (data generation, `step_action` once per 30 Hz step) and by closed-loop evaluation
(`reset(task, seed, split)` / `step(action_chunk) -> (obs, progress, done)`). Everything is deterministic given
(task, seed, split): the layout, the start pose and the expert's randomness come from separate seeded streams.

Observation dict:
    state  (16,)        [q_L(7), g_L, q_R(7), g_R], g in [0, 1], 1 = open
    images {base, left_wrist, right_wrist}: uint8 (H, W, 3)   (empty dict when rendering is off)
    wrench (4, 2, 6)    the four 120 Hz samples of the last control step; arm axis [right, left];
                        [fx fy fz tx ty tz] of `{arm}_ft_force` / `{arm}_ft_torque` in the sensor (site) frame
    time   float        seconds since reset
"""

from __future__ import annotations

import os
import sys

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from amc_jax.sim import scene as sc
from amc_jax.sim.control import ArmIK
from amc_jax.sim.tasks import make_task
from amc_jax.sim.tasks.base import SPLITS
from amc_jax.sim.tasks.base import Layout
from amc_jax.sim.tasks.base import Task

SETTLE_STEPS = 48  # physics steps (0.1 s) after reset so that objects come to rest on the table


def seed_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators for the layout, the start pose and the expert (all from one integer seed)."""
    ss = np.random.SeedSequence(int(seed))
    lay, start, expert = ss.spawn(3)
    return {
        "layout": np.random.default_rng(lay),
        "start": np.random.default_rng(start),
        "expert": np.random.default_rng(expert),
    }


class SimEnv:
    """The built-in dual-arm world for one task family and one layout (see module docstring for obs)."""

    def __init__(
        self,
        task: Task,
        layout: Layout,
        *,
        seed: int = 0,
        image_size: tuple[int, int] = (96, 96),
        render: bool = True,
        robot_xml=None,
    ):
        self.task = task
        self.layout = layout
        self.seed = int(seed)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.render_enabled = bool(render)
        self.model, self.info = sc.build_scene(task, layout, image_size=self.image_size, robot_xml=robot_xml)
        self.data = mujoco.MjData(self.model)
        self.ik = ArmIK(self.model, self.info)
        self._renderer: mujoco.Renderer | None = None
        self._substeps = int(round(1.0 / (sc.CONTROL_HZ * self.model.opt.timestep)))
        if self._substeps % sc.WRENCH_PER_STEP:
            raise ValueError(
                f"timestep {self.model.opt.timestep} gives {self._substeps} substeps per 30 Hz step,"
                f" not a multiple of {sc.WRENCH_PER_STEP} wrench samples"
            )
        self.steps = 0
        self.last_action = sc.home_state16()
        self._wrench = np.zeros((sc.WRENCH_PER_STEP, 2, 6))
        self.rng_expert = seed_streams(self.seed)["expert"]

    # ------------------------------------------------------------------ construction
    @classmethod
    def make(
        cls,
        task: Task | str,
        seed: int,
        split: str = "train",
        image_size: tuple[int, int] = (96, 96),
        *,
        render: bool = True,
        robot_xml=None,
    ) -> SimEnv:
        """Sample the layout of (task, seed, split), build the scene and reset."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        task = make_task(task)
        layout = task.sample_layout(seed_streams(seed)["layout"], split)
        if layout.split != split or layout.family != task.family:
            raise ValueError(f"{type(task).__name__}.sample_layout returned {layout.family}/{layout.split}")
        env = cls(task, layout, seed=seed, image_size=image_size, render=render, robot_xml=robot_xml)
        env.reset()
        return env

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort; Renderer must be closed to avoid EGL noise at exit
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ reset / step
    def reset(self, task: Task | str | None = None, seed: int | None = None, split: str | None = None) -> dict:
        """Reset to the start of the episode; with (task, seed, split) given, rebuild that layout first."""
        if task is not None or seed is not None or split is not None:
            new_task = make_task(task) if task is not None else self.task
            new_seed = self.seed if seed is None else int(seed)
            new_split = self.layout.split if split is None else split
            if split is not None and split not in SPLITS:
                raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
            layout = new_task.sample_layout(seed_streams(new_seed)["layout"], new_split)
            if (new_task.family, layout) != (self.task.family, self.layout):
                self.close()
                self.__init__(new_task, layout, seed=new_seed, image_size=self.image_size, render=self.render_enabled)
            self.seed = new_seed
        mujoco.mj_resetData(self.model, self.data)
        self.rng_expert = seed_streams(self.seed)["expert"]
        q16 = np.asarray(self.task.initial_qpos(sc.home_state16(), self.layout), dtype=np.float64)
        if q16.shape != (sc.STATE_DIM,):
            raise ValueError(f"{type(self.task).__name__}.initial_qpos must return shape (16,), got {q16.shape}")
        self._set_robot_qpos(q16)
        self._set_ctrl(q16)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(self.model, self.data)
        self.data.time = 0.0
        self.steps = 0
        self.last_action = q16.copy()
        w = self._read_wrench()
        self._wrench = np.repeat(w[None], sc.WRENCH_PER_STEP, axis=0)
        return self.observe()

    def _set_robot_qpos(self, q16: np.ndarray) -> None:
        for arm, (q, g) in sc.split_state16(q16).items():
            ids = self.info.arms[arm]
            self.data.qpos[ids.qpos_adr] = np.clip(q, ids.joint_range[:, 0], ids.joint_range[:, 1])
            self.data.qpos[ids.finger_qpos_adr] = float(np.clip(g, 0.0, 1.0)) * ids.finger_travel

    def _set_ctrl(self, a16: np.ndarray) -> None:
        for arm, (q, g) in sc.split_state16(a16).items():
            ids = self.info.arms[arm]
            self.data.ctrl[ids.act_ids] = np.clip(q, ids.joint_range[:, 0], ids.joint_range[:, 1])
            self.data.ctrl[ids.gripper_act] = float(np.clip(g, 0.0, 1.0))

    def _read_wrench(self) -> np.ndarray:
        out = np.empty((2, 6))
        for k, arm in enumerate(sc.ARMS):  # [right, left]
            ids = self.info.arms[arm]
            out[k, :3] = self.data.sensordata[ids.force_adr : ids.force_adr + 3]
            out[k, 3:] = self.data.sensordata[ids.torque_adr : ids.torque_adr + 3]
        return out

    def step_action(self, action16: np.ndarray, *, render: bool | None = None) -> dict:
        """One 30 Hz step towards joint-position targets action16 (state layout); returns the new obs."""
        a = np.asarray(action16, dtype=np.float64).reshape(-1)
        if a.shape[0] == sc.ACTION_DIM:
            a = a[: sc.STATE_DIM]
        if a.shape != (sc.STATE_DIM,):
            raise ValueError(f"action must have 16 (or 32, padded) entries, got shape {np.shape(action16)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains non-finite values: {a}")
        self._set_ctrl(a)
        self.last_action = a.copy()
        per_sample = self._substeps // sc.WRENCH_PER_STEP
        for k in range(sc.WRENCH_PER_STEP):
            for _ in range(per_sample):
                mujoco.mj_step(self.model, self.data)
            self._wrench[k] = self._read_wrench()
        self.steps += 1
        return self.observe(render=render)

    def step(self, action_chunk: np.ndarray) -> tuple[dict, float, bool]:
        """Closed-loop API: execute the chunk (n, 32) or (n, 16); return (obs, progress in [0, 1], done).

        done when task.success (all points earned) or the episode reached task.max_steps; the remaining actions of
        the chunk are then not executed. Images are rendered once, for the returned obs.
        """
        chunk = np.asarray(action_chunk, dtype=np.float64)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[1] not in (sc.STATE_DIM, sc.ACTION_DIM) or len(chunk) == 0:
            raise ValueError(f"action_chunk must be (n, 16) or (n, 32) with n >= 1, got {np.shape(action_chunk)}")
        done = False
        progress = 0.0
        for a in chunk:
            self.step_action(a, render=False)
            progress = self.normalized_progress()
            done = self.task.success(self, self.layout) or self.steps >= self.task.max_steps
            if done:
                break
        return self.observe(), progress, done

    def normalized_progress(self) -> float:
        p = float(self.task.progress(self, self.layout)) / float(self.task.max_points)
        return float(np.clip(p, 0.0, 1.0))

    # ------------------------------------------------------------------ observation
    def observe(self, *, render: bool | None = None) -> dict:
        do_render = self.render_enabled if render is None else (render and self.render_enabled)
        return {
            "state": self.state16(),
            "images": self.render() if do_render else {},
            "wrench": self._wrench.copy(),
            "time": self.steps / sc.CONTROL_HZ,
        }

    def state16(self) -> np.ndarray:
        parts = {}
        for arm in sc.ARMS:
            ids = self.info.arms[arm]
            q = self.data.qpos[ids.qpos_adr].copy()
            g = float(np.clip(self.data.ten_length[ids.gripper_tendon], 0.0, 1.0))
            parts[arm] = (q, g)
        return sc.join_state16(*parts["left"], *parts["right"])

    def gripper_opening(self, arm: str) -> float:
        """Distance between the two finger pads' travel (m), 0 = closed."""
        ids = self.info.arms[arm]
        return float(self.data.qpos[ids.finger_qpos_adr].sum())

    def _base(self) -> tuple[np.ndarray, np.ndarray]:
        b = self.info.base_body
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def tcp_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and orientation (3, 3) (link7's frame) in the robot base frame."""
        if arm not in self.info.arms:
            raise ValueError(f"unknown arm {arm!r}; expected one of {sc.ARMS}")
        ids = self.info.arms[arm]
        R = self.data.xmat[ids.link7].reshape(3, 3)
        p = self.data.xpos[ids.link7] + sc.TCP_OFFSET * R[:, 2]
        pb, Rb = self._base()
        return Rb.T @ (p - pb), Rb.T @ R

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and orientation (3, 3) of body `name` in the robot base frame."""
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise ValueError(f"no body named {name!r} in this scene")
        pb, Rb = self._base()
        return Rb.T @ (self.data.xpos[i] - pb), Rb.T @ self.data.xmat[i].reshape(3, 3)

    def arm_q(self, arm: str) -> np.ndarray:
        return self.data.qpos[self.info.arms[arm].qpos_adr].copy()

    def render(self) -> dict[str, np.ndarray]:
        """RGB images (H, W, 3) uint8 from the three cameras; shadows and reflections off for speed."""
        if self._renderer is None:
            h, w = self.image_size
            self._renderer = mujoco.Renderer(self.model, height=h, width=w)
            self._scene_opt = mujoco.MjvOption()
        out = {}
        for key, cam in self.info.cameras.items():
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._scene_opt)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            out[key] = self._renderer.render().copy()
        return out
