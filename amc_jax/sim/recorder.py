"""Record one scripted-expert episode of the built-in simulation as LeRobot frames (`lerobot.EpisodeData`).

Frame t pairs the observation o_t with the action a_t the expert commanded from it (LeRobot convention): the
robot state and images at t, the four 120 Hz wrench samples of the step that led to t, and the subtask text the
expert was executing. Actions are the 16 joint-position targets in the state layout, zero-padded to 32.

With `noise` (`sim.perturb.ExecutionNoise`, DART), the robot executes the expert's command plus noise on the arm
joints while the frame records the clean command: the states leave the expert's path and the actions lead back.

Feature keys (WORKSPACE "Dataset"): observation.state (16), action (32), observation.images.{base, left_wrist,
right_wrist} (H, W, 3) uint8, observation.wrench (4, 2, 6) with arm axis [right, left].
"""

from __future__ import annotations

import numpy as np

from amc_jax.lerobot import EpisodeData
from amc_jax.sim import scene as sc
from amc_jax.sim.env import SimEnv
from amc_jax.sim.perturb import ARM_JOINT_DIMS
from amc_jax.sim.perturb import ExecutionNoise

STATE_NAMES = [f"left_joint{i}" for i in range(1, 8)] + ["left_gripper"]
STATE_NAMES += [f"right_joint{i}" for i in range(1, 8)] + ["right_gripper"]
FEATURE_NAMES = {
    "observation.state": STATE_NAMES,
    "action": STATE_NAMES + [f"pad{i}" for i in range(sc.ACTION_DIM - sc.STATE_DIM)],
    "observation.wrench": ["sample", "arm", "component"],
}
IMAGE_FEATURE = {cam: f"observation.images.{cam}" for cam in sc.CAMERAS}
INFO_EXTRA = {
    "amc": {
        "state_layout": "[q_L(7), g_L, q_R(7), g_R]; g in [0, 1], 1 = open",
        "action_layout": "joint position targets in the state layout, zero-padded to 32",
        "wrench": "observation.wrench (4, 2, 6): 4 samples at 120 Hz per frame (the last at the frame's time), "
        "arm axis [right, left], [fx fy fz tx ty tz] of the wrist F/T sensor in its site frame",
        "wrench_hz": sc.WRENCH_HZ,
        "tcp_offset_m": sc.TCP_OFFSET,
        "table_top_z": sc.TABLE_TOP_Z,
    }
}


def record_episode(
    task,
    seed: int,
    split: str = "train",
    *,
    image_size: tuple[int, int] = (96, 96),
    render: bool = True,
    dataset_split: str | None = None,
    noise: ExecutionNoise | None = None,
    noise_seed: int = 0,
) -> tuple[EpisodeData, dict]:
    """Run task's scripted expert for (seed, split) and return (episode, summary).

    split: the layout distribution (train / ood); dataset_split: the split the episode is written under (default
    `split`; "heldout" for training-distribution episodes that training never reads). noise / noise_seed: DART
    execution noise (module docstring); the layout depends on `seed` only, so a noisy copy shares its layout.
    summary: family, seed, split (the dataset split), frames, progress (normalized), success, layout (JSON), and
    with noise: execution_noise (its parameters and seed) and noise_rms_rad (the offsets actually drawn).
    """
    dataset_split = split if dataset_split is None else str(dataset_split)
    proc = noise.process(noise_seed) if noise is not None and noise.sigma > 0 else None
    drawn = []
    with SimEnv.make(task, seed, split, image_size, render=render) as env:
        obs = env.observe()
        states, actions, wrenches, subtasks = [], [], [], []
        images = {cam: [] for cam in sc.CAMERAS}
        for subtask, a16 in env.task.expert(env, env.layout, env.rng_expert):
            a16 = np.asarray(a16, dtype=np.float64)
            if a16.shape != (sc.STATE_DIM,):
                raise ValueError(f"{type(env.task).__name__}.expert yielded an action of shape {a16.shape}, not (16,)")
            states.append(obs["state"])
            wrenches.append(obs["wrench"])
            actions.append(np.pad(a16, (0, sc.ACTION_DIM - sc.STATE_DIM)))
            subtasks.append(str(subtask))
            if render:
                for cam in sc.CAMERAS:
                    images[cam].append(obs["images"][cam])
            last = env.steps + 1 >= env.task.max_steps
            executed = a16
            if proc is not None:
                off = proc.next()
                drawn.append(off)
                executed = a16 + off
            obs = env.step_action(executed, render=render and not last)
            if last:
                break
        if not states:
            raise RuntimeError(f"{type(env.task).__name__}.expert yielded no action")
        progress = env.normalized_progress()
        frames = {
            "observation.state": np.asarray(states, np.float32),
            "action": np.asarray(actions, np.float32),
            "observation.wrench": np.asarray(wrenches, np.float32),
        }
        if render:
            for cam in sc.CAMERAS:
                frames[IMAGE_FEATURE[cam]] = np.asarray(images[cam], np.uint8)
        summary = {
            "family": env.task.family,
            "seed": int(seed),
            "split": dataset_split,
            "frames": len(states),
            "progress": float(progress),
            "success": bool(progress >= 1.0 - 1e-6 or env.task.success(env, env.layout)),
            "layout": env.layout.to_json(),
        }
        if proc is not None:
            summary["execution_noise"] = {**noise.to_json(), "seed": int(noise_seed)}
            summary["noise_rms_rad"] = float(np.sqrt(np.mean(np.square(np.asarray(drawn)[:, ARM_JOINT_DIMS]))))
        meta = {k: summary[k] for k in ("family", "seed", "progress", "success", "layout", "execution_noise")
                if k in summary}  # fmt: skip
        episode = EpisodeData(
            frames=frames, task=env.task.task_text(env.layout), subtasks=subtasks, split=dataset_split, meta=meta
        )
    return episode, summary
