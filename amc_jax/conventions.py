"""Cross-cutting conventions: the facts several rooms must agree on, written once (SPEC section 1).

Beside `atoms.py` on the ground floor (imports only `amc_jax.atoms`), so every layer may read it:

  timing      30 Hz control frames, 120 Hz wrench: SAMPLES_PER_FRAME = 4 wrench samples per frame / action step
  windows     the force route's end-aligned windows: SLOW_SAMPLES = 120 (frames f-29 .. f), FAST_SAMPLES = 40
              (at most 40 post-anchor samples), FUTURE_SAMPLES = 200 (B1's predictor horizon)
  RTC         the offsets i (actions executed since the anchor) at which the force route revises z_exec
  bounds      theta_max of the bounded spherical updates and the free cone of their hinge, in degrees (the paper's
              values; a run sets its own through `TrainConfig.model`, see `amc_jax.nn.config.ModelOptions`)
  labels      `LabelKind`: the per-arm label kind codes of the FK labels and the training batch
  cameras     the robot's three views and the model's image slots, in the same order
  state       `StateLayout`: where each arm's joints and gripper sit in the state / action vector

Arm order: every ordered pair and arm axis is [right, left] (`atoms.ARMS`, index 0 = right); only the state and
action VECTORS follow the SPEC's [q_L(J), g_L, q_R(J), g_R], and `StateLayout` is the one place that knows it.

Axis legend: S state dims, J joints of one arm; `...` any leading axes.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from amc_jax.atoms import ARMS

__all__ = [
    "ACTION_DIM",
    "ARMS",
    "ATOMIC_LABEL_KINDS",
    "CAMERAS",
    "CAMERA_SLOTS",
    "CONTROL_HZ",
    "FAST_SAMPLES",
    "FREE_ANGLE_DEG",
    "FUTURE_SAMPLES",
    "LABEL_KIND_NAMES",
    "NUM_LABEL_KINDS",
    "RTC_OFFSETS",
    "SAMPLES_PER_FRAME",
    "SLOT_OF_CAMERA",
    "SLOW_SAMPLES",
    "STATE_ARM_ORDER",
    "STATE_DIM",
    "THETA_MAX_DEG",
    "WRENCH_DIM",
    "WRENCH_HZ",
    "LabelKind",
    "StateLayout",
    "arm_index",
]

# ------------------------------------------------------------------------------------------------ timing

CONTROL_HZ = 30  # frames / action steps per second
WRENCH_HZ = 120  # wrist F/T samples per second
SAMPLES_PER_FRAME = WRENCH_HZ // CONTROL_HZ  # 4: also the force encoder's samples per token (120 Hz -> 30 Hz)
WRENCH_DIM = 6  # [fx fy fz tx ty tz] in the sensor frame

# ------------------------------------------------------------------------------------- force windows, RTC

SLOW_SAMPLES = 120  # newest samples up to the anchor frame -> 30 slow tokens
FAST_SAMPLES = 40  # newest post-anchor samples at an RTC offset -> 10 fast tokens
FUTURE_SAMPLES = 200  # B1: future samples the force predictor forecasts
RTC_OFFSETS = (0, 10, 20, 30, 40)  # actions executed since the anchor when z_exec is recomputed

# ---------------------------------------------------------------------------------------------- bounds

THETA_MAX_DEG = 45.0  # paper: z_M = S(d_M, r_M; pi/4) and z_exec = S(z_M, z_F; pi/4); also the hinge's cap
FREE_ANGLE_DEG = 20.0  # paper: penalty-free cone of the free-cone hinge

# ---------------------------------------------------------------------------------------------- labels


class LabelKind(enum.IntEnum):
    """Per-arm label kind (SPEC section 2): the codes of `label_kind` in the label sidecar and the training batch."""

    NONE = 0  # no usable label
    SINGLE = 1  # one atom
    DUAL = 2  # two compatible atoms
    DROP = 3  # no strict label: the frozen Top-5 mixture is the target
    HOLD = 4  # the arm holds still (the "hold" atom)


NUM_LABEL_KINDS = len(LabelKind)
LABEL_KIND_NAMES = tuple(k.name.lower() for k in LabelKind)  # ("none", "single", "dual", "drop", "hold")
# Kinds with a strict atomic target (single / dual / hold). Plain ints: config defaults are dumped to JSON as numbers.
ATOMIC_LABEL_KINDS = (int(LabelKind.SINGLE), int(LabelKind.DUAL), int(LabelKind.HOLD))

# --------------------------------------------------------------------------------------------- cameras

CAMERAS = ("base", "left_wrist", "right_wrist")  # the robot's views (dataset `observation.images.{view}`)
CAMERA_SLOTS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")  # the model's image slots (openpi names)
SLOT_OF_CAMERA = dict(zip(CAMERAS, CAMERA_SLOTS, strict=True))

# ------------------------------------------------------------------------------------------ state layout

STATE_DIM = 16  # the built-in robot: 2 arms x (7 joints + 1 gripper)
ACTION_DIM = 32  # the pi0.5 action interface; the first STATE_DIM entries drive the robot, the rest is padding
STATE_ARM_ORDER = ("left", "right")  # arm order INSIDE the state vector (SPEC); everywhere else: ARMS


def arm_index(arm: int | str) -> int:
    """0 for the right arm, 1 for the left (`ARMS` order); accepts the index or the name."""
    if isinstance(arm, str):
        if arm not in ARMS:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
        return ARMS.index(arm)
    if arm not in (0, 1) or isinstance(arm, bool):
        raise ValueError(f"arm index must be 0 (right) or 1 (left), got {arm!r}")
    return int(arm)


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Where each arm's joints and gripper sit in the state / action vector [q_L(J), g_L, q_R(J), g_R].

    Build it with `StateLayout.builtin()` (the built-in robot) or `StateLayout.from_dims(state_dim)`; nothing else
    should construct one, so a robot-spec driven layout replaces just these two. Arms are named or indexed in the
    `ARMS` order [right, left] (0 = right), although the vector starts with the left arm. Action vectors share the
    layout on their first `state_dim` entries (the rest is padding).
    """

    state_dim: int = STATE_DIM

    def __post_init__(self):
        if self.state_dim < 4 or self.state_dim % 2:
            raise ValueError(f"state_dim must be even and >= 4 ([q_L, g_L, q_R, g_R]), got {self.state_dim}")

    @classmethod
    def builtin(cls) -> StateLayout:
        """The built-in dual 7-DoF robot: 16 dims."""
        return cls(STATE_DIM)

    @classmethod
    def from_dims(cls, state_dim: int) -> StateLayout:
        """Two arms with equal DoF and one gripper each in `state_dim` dims."""
        return cls(int(state_dim))

    @property
    def joints_per_arm(self) -> int:
        return self.state_dim // 2 - 1

    def _start(self, arm: int | str) -> int:
        # Left arm block first in the vector (STATE_ARM_ORDER), each block J joints then the gripper.
        return (self.joints_per_arm + 1) * STATE_ARM_ORDER.index(ARMS[arm_index(arm)])

    def joint_slice(self, arm: int | str) -> slice:
        """Slice of one arm's joints."""
        s = self._start(arm)
        return slice(s, s + self.joints_per_arm)

    def joint_dims(self, arm: int | str) -> np.ndarray:
        """Indices of one arm's joints, (J,)."""
        sl = self.joint_slice(arm)
        return np.arange(sl.start, sl.stop)

    def gripper_dim(self, arm: int | str) -> int:
        """Index of one arm's gripper value g in [0, 1] (1 = open)."""
        return self._start(arm) + self.joints_per_arm

    @property
    def arm_joint_dims(self) -> np.ndarray:
        """Joint indices of both arms in vector order [q_L, q_R] (grippers excluded), (2 J,)."""
        return np.concatenate([self.joint_dims(arm) for arm in STATE_ARM_ORDER])

    @property
    def arm_channels(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """[right, left] (start, stop) of each arm's joints."""
        return tuple((self.joint_slice(a).start, self.joint_slice(a).stop) for a in ARMS)  # type: ignore[return-value]

    def delta_mask(self, width: int | None = None) -> np.ndarray:
        """Bool mask over `width` (default state_dim) dims: True on arm joints (delta-encoded), False elsewhere."""
        width = self.state_dim if width is None else width
        if width < self.state_dim:
            raise ValueError(f"delta mask width {width} is narrower than the state ({self.state_dim})")
        m = np.zeros(width, dtype=bool)
        m[self.arm_joint_dims] = True
        return m

    def _check(self, x) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim < 1 or x.shape[-1] < self.state_dim:
            raise ValueError(
                f"expected a state/action vector with at least {self.state_dim} entries "
                f"([q_L, g_L, q_R, g_R]), got shape {x.shape}"
            )
        return x

    def joints(self, x, arm: int | str) -> np.ndarray:
        """One arm's joints of a state / action vector, (..., J)."""
        return self._check(x)[..., self.joint_slice(arm)]

    def gripper(self, x, arm: int | str) -> np.ndarray:
        """One arm's gripper value of a state / action vector, (...)."""
        return self._check(x)[..., self.gripper_dim(arm)]

    def split(self, x) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{arm: (joints (..., J), gripper (...))} of a state / action vector, for both arms."""
        x = self._check(x)
        return {arm: (x[..., self.joint_slice(arm)], x[..., self.gripper_dim(arm)]) for arm in ARMS}

    def join(self, arms: dict[str, tuple]) -> np.ndarray:
        """Inverse of `split`: {arm: (joints (J,), gripper)} for both arms -> the float64 vector (state_dim,)."""
        missing = [a for a in ARMS if a not in arms]
        if missing:
            raise ValueError(f"StateLayout.join needs both arms {ARMS}, missing {missing}")
        out = np.zeros(self.state_dim, np.float64)
        for arm in ARMS:
            q, g = arms[arm]
            q = np.asarray(q, np.float64)
            if q.shape != (self.joints_per_arm,):
                raise ValueError(f"{arm} arm: expected {self.joints_per_arm} joints, got shape {q.shape}")
            out[self.joint_slice(arm)] = q
            out[self.gripper_dim(arm)] = float(g)
        return out
