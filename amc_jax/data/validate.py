"""Dataset values checked once, when the columns are opened, so a bad frame is named instead of failing later.

Whole columns, vectorized (the pipeline loads them whole anyway). A failure raises `DataError` naming the dataset,
the feature, the episode and frame (and the global frame index), the channel and its value, and how many frames in
all break the rule:

- `observation.state`, the state-layout channels of `action` and `observation.wrench` must be finite;
- state and action joint channels must lie within the robot's joint limits (+ `JOINT_MARGIN` rad) and grippers in
  [0, 1] (+ `GRIPPER_MARGIN`) when the dataset names a robot this project knows (info.json `robot_type`
  "amc_dual_arm": the built-in robot, whose limits are read from its MJCF);
- or, for your own robot, within its model's joint ranges (`limits_of_robot`; the robot from `data.robot` / `--robot`
  or the label sidecar's `--robot SPEC --model M`, `robot_layout.resolve_robot`);
- otherwise, once norm stats are known (`check_stats_range`, called by the loader): within `RANGE_FACTOR` quantile
  ranges around [q01, q99] of the state stats (raw action targets share the state layout).

Axis legend: N frames, D channels.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

__all__ = [
    "DataError",
    "StateLimits",
    "check_columns",
    "check_stats_range",
    "check_values",
    "check_wrench",
    "limits_of_robot",
    "robot_limits",
]

JOINT_MARGIN = 0.05  # rad beyond a joint limit still accepted (position-controlled joints overshoot slightly)
GRIPPER_MARGIN = 0.05  # gripper values in [-0.05, 1.05]
RANGE_FACTOR = 10.0  # without a robot: values more than 10 (q99 - q01) outside [q01, q99] are rejected
BUILTIN_ROBOTS = ("amc_dual_arm",)
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


class DataError(ValueError):
    """A dataset value is invalid (non-finite or out of range); the message names the episode and frame."""


@dataclasses.dataclass(frozen=True)
class StateLimits:
    """Per-channel [lo, hi] of a state vector and the channel names, from a robot."""

    lo: np.ndarray
    hi: np.ndarray
    names: tuple[str, ...]
    source: str


@functools.lru_cache(maxsize=4)
def _builtin_limits() -> StateLimits:
    import mujoco

    from amc_jax.kinematics import Robot

    robot = Robot.builtin()
    m, spec = robot.model, robot.spec
    lo, hi, names = np.zeros(spec.state_dim), np.zeros(spec.state_dim), [""] * spec.state_dim
    for arm_name, (qs, gs) in spec.state_slices().items():
        arm = spec.arm(arm_name)
        for i, joint in zip(range(qs.start, qs.stop), arm.joints):
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
            r = m.jnt_range[j] if m.jnt_limited[j] else (-np.inf, np.inf)
            lo[i], hi[i], names[i] = r[0] - JOINT_MARGIN, r[1] + JOINT_MARGIN, joint
        if gs is not None:
            lo[gs], hi[gs], names[gs.start] = -GRIPPER_MARGIN, 1.0 + GRIPPER_MARGIN, f"{arm_name}_gripper"
    return StateLimits(lo, hi, tuple(names), "the joint limits of robot amc_dual_arm")


def limits_of_robot(resolved) -> StateLimits | None:
    """The state limits of a `robot_layout.resolve_robot` result (Robot, what it is); None passes through."""
    if resolved is None:
        return None
    robot, what = resolved
    lo, hi, names = robot.state_limits(JOINT_MARGIN, GRIPPER_MARGIN)
    return StateLimits(lo, hi, names, f"the joint limits of {what} (+{JOINT_MARGIN} rad; grippers [0, 1])")


def robot_limits(dataset, state_dim: int) -> StateLimits | None:
    """The state limits of the robot the dataset names (info.json robot_type), if this project knows it and its
    state width matches; else None."""
    info = getattr(dataset, "info", None) or {}
    if info.get("robot_type") not in BUILTIN_ROBOTS:
        return None
    limits = _builtin_limits()
    return limits if len(limits.lo) == state_dim else None


def _locator(dataset):
    """global frame -> (episode, frame within it), from the dataset's episode bounds (None if it has none)."""
    n_eps = getattr(dataset, "num_episodes", None)
    if n_eps is None or not hasattr(dataset, "episode_bounds"):
        return lambda f: None
    starts = np.array([dataset.episode_bounds(e)[0] for e in range(int(n_eps))], np.int64)

    def locate(f: int):
        if not len(starts):
            return None
        ep = int(np.searchsorted(starts, f, side="right") - 1)
        return ep, int(f - starts[ep])

    return locate


def _where(dataset) -> str:
    root = getattr(dataset, "root", None)
    return f"dataset {root}" if root is not None else f"{type(dataset).__name__}"


def check_values(
    values: np.ndarray,
    key: str,
    *,
    where: str,
    locate=lambda f: None,
    names: Sequence[str] | None = None,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    range_text: str = "",
    rows: np.ndarray | None = None,
) -> None:
    """Raise DataError for the first frame of `values` (N, ...) with a non-finite value, or one outside [lo, hi]
    (broadcast over the trailing axes). `rows` are the global frame indices of `values` (default 0..N-1);
    `locate(global frame) -> (episode, frame in episode)` names the frame."""
    x = np.asarray(values)
    flat = x.reshape(len(x), -1)
    bad = ~np.isfinite(flat)
    reason = "not finite"
    if not bad.any() and lo is not None:
        lo_f = np.broadcast_to(np.asarray(lo, np.float64), x.shape[1:]).reshape(-1)
        hi_f = np.broadcast_to(np.asarray(hi, np.float64), x.shape[1:]).reshape(-1)
        bad = (flat < lo_f) | (flat > hi_f)
        reason = "out of range"
    bad_rows = np.flatnonzero(bad.any(axis=1))
    if not len(bad_rows):
        return
    f = int(bad_rows[0])
    c = int(np.flatnonzero(bad[f])[0])
    chan = names[c] if names is not None and c < len(names) else _channel(x.shape[1:], c)
    g = f if rows is None else int(rows[f])
    loc = locate(g)
    at = f"episode {loc[0]}, frame {loc[1]} (global frame {g})" if loc else f"frame {g}"
    msg = f"{where}: {key} at {at}: {chan} = {float(flat[f, c]):g} is {reason}"
    if reason == "out of range":
        msg += f" [{lo_f[c]:g}, {hi_f[c]:g}] ({range_text})"
    if len(bad_rows) > 1:
        msg += f"; {len(bad_rows)} frames in all"
    raise DataError(msg)


def _channel(shape: tuple[int, ...], c: int) -> str:
    if len(shape) == 3 and shape[1:] == (2, 6):  # wrench (samples, arm [right, left], axis)
        k, arm, a = np.unravel_index(c, shape)
        return f"sample {k} of the {('right', 'left')[arm]} arm's {WRENCH_AXES[a]}"
    idx = np.unravel_index(c, shape) if shape else ()
    return f"channel {', '.join(str(int(i)) for i in idx)}"


def check_columns(
    dataset,
    *,
    states: np.ndarray,
    actions: np.ndarray | None = None,
    wrench: np.ndarray | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    wrench_key: str | None = "observation.wrench",
    limits: StateLimits | None = None,
) -> StateLimits | None:
    """Open-time checks of the raw columns (see the module docstring); returns the robot limits applied, if any.

    `limits`: your robot's (`limits_of_robot`), used when its width is the state's; else the dataset's named robot.
    `actions` are in the state's column order."""
    where, locate = _where(dataset), _locator(dataset)
    d = states.shape[1]
    limits = limits if limits is not None and len(limits.lo) == d else robot_limits(dataset, d)
    kw = {} if limits is None else {"lo": limits.lo, "hi": limits.hi, "range_text": limits.source}
    names = limits.names if limits is not None else None
    check_values(states, state_key, where=where, locate=locate, names=names, **kw)
    if actions is not None:
        check_values(actions[:, :d], action_key, where=where, locate=locate, names=names, **kw)
        pad = [f"channel {d + i} (padding)" for i in range(actions.shape[1] - d)]
        check_values(actions[:, d:], action_key, where=where, locate=locate, names=pad)  # padding: finite
    if wrench is not None:
        check_wrench(dataset, wrench, wrench_key)
    return limits


def check_wrench(dataset, wrench: np.ndarray, key: str = "observation.wrench") -> None:
    """Every wrench sample finite (no physical bound: contact forces have no natural limit)."""
    check_values(wrench, key, where=_where(dataset), locate=_locator(dataset))


def check_stats_range(dataset, stats, *, states: np.ndarray, actions: np.ndarray | None = None,
                      frames: np.ndarray | None = None, state_key: str = "observation.state",
                      action_key: str = "action", limits: StateLimits | None = None) -> None:  # fmt: skip
    """Without known robot limits: states and action targets of the training `frames` (global indices; default all)
    within RANGE_FACTOR quantile ranges of the state stats' [q01, q99] (a unit-free bound that catches 1e6-rad
    joints and a gripper of 50, not long tails)."""
    d = states.shape[1]
    known = (limits is not None and len(limits.lo) == d) or robot_limits(dataset, d) is not None
    if known or "state" not in stats or stats["state"].dim != d:
        return
    s = stats["state"]
    q01, q99 = np.asarray(s.q01, np.float64), np.asarray(s.q99, np.float64)
    width = np.maximum(q99 - q01, 1e-6)
    lo, hi = q01 - RANGE_FACTOR * width, q99 + RANGE_FACTOR * width
    text = f"{RANGE_FACTOR:g} quantile ranges around the norm stats' [q01, q99]"
    where, locate = _where(dataset), _locator(dataset)
    rows = np.arange(len(states)) if frames is None else np.asarray(frames, np.int64)
    kw = {"where": where, "locate": locate, "lo": lo, "hi": hi, "range_text": text, "rows": rows}
    check_values(states[rows], state_key, **kw)
    if actions is not None:
        check_values(actions[rows, :d], action_key, **kw)
