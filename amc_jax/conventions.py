"""Cross-cutting conventions: the facts several rooms must agree on, written once (SPEC section 1).

Beside `atoms.py` on the ground floor (imports only `amc_jax.atoms`), so every layer may read it:

  timing      30 Hz control frames, 120 Hz wrench: SAMPLES_PER_FRAME = 4 wrench samples per frame / action step
  windows     the force route's end-aligned windows: SLOW_SAMPLES = 120 (frames f-29 .. f), FAST_SAMPLES = 40
              (at most 40 post-anchor samples), FUTURE_SAMPLES = 200 (B1's predictor horizon)
  RTC         the offsets i (actions executed since the anchor) at which the force route revises z_exec
  bounds      theta_max of the bounded spherical updates and the free cone of their hinge, in degrees (the paper's
              values; a run sets its own through `TrainConfig.model`, see `amc_jax.nn.config.ModelOptions`)
  labels      `LabelKind`: the per-arm label kind codes of the FK labels and the training batch
  cameras     the robot's three views and the model's image slots, in the same order; `CAMERA_ALIASES`, every
              name an observation may give an image under (view, dataset key, slot) -> its slot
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
    "CAMERA_ALIASES",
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
    "STAGES",
    "STATE_ARM_ORDER",
    "STATE_DIM",
    "THETA_MAX_DEG",
    "WRENCH_DIM",
    "WRENCH_HZ",
    "LabelKind",
    "StateLayout",
    "arm_index",
    "fast_window_valid",
    "has_state_channels",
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


def fast_window_valid(rtc_offset, fast_samples: int = FAST_SAMPLES, samples_per_frame: int = SAMPLES_PER_FRAME, xp=np):
    """Which entries of the end-aligned fast window exist at RTC offset i: the last min(4 i, fast_samples).

    `rtc_offset` of shape (...) gives a bool mask (..., fast_samples); `xp` is the array module (numpy, or
    `jax.numpy` inside a traced function). The one statement of the rule: the loader, the model's zero histories
    and the server all call it."""
    n = xp.minimum(samples_per_frame * xp.asarray(rtc_offset, xp.int32), fast_samples)
    return xp.arange(fast_samples) >= (fast_samples - n)[..., None]


def has_state_channels(channels: int) -> bool:
    """Whether a force sample of `channels` carries the robot's state after its WRENCH_DIM wrench channels."""
    return channels > WRENCH_DIM


# ---------------------------------------------------------------------------------------------- stages

STAGES = ("zt", "zm", "b1", "b2")  # the training stages in order (SPEC section 3; `amc_jax.training.stages`)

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
# The simulator's camera names (SimEnv obs), the dataset's keys and the slots themselves, mapped to the model's slots:
# what an observation dict may key its images by (the inference input assembly and the serving client read it).
CAMERA_ALIASES = {
    **SLOT_OF_CAMERA,
    **{f"observation.images.{view}": slot for view, slot in SLOT_OF_CAMERA.items()},
    **{s: s for s in CAMERA_SLOTS},
}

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
    """Where each arm's joints and gripper sit in the state / action vector.

    Built by the robot spec (`amc_jax.kinematics.RobotSpec.layout()`: any column order, one or two arms, a gripper
    per arm or none, columns the robot does not use), by `StateLayout.builtin()` (the built-in robot's
    [q_L(7), g_L, q_R(7), g_R]) or, for a stored layout, `StateLayout.from_dict`. `StateLayout(d)` /
    `from_dims(d)` keep the old guess (two equal arms with grippers, [q_L, g_L, q_R, g_R]) for callers that hold a
    width only; consumers of a real dataset get the spec's layout (`amc_jax.data.robot_layout`).

    Arms are named or indexed in the `ARMS` order [right, left] (0 = right). An absent arm (single-arm robot) has no
    joints and no gripper: `present` says which arms exist, and its atoms / codebook rows are masked out of the losses
    and metrics. Action vectors share the state layout on their first `state_dim` entries (the rest is padding); a
    dataset whose action columns are ordered differently is reordered on reading (`action_columns`).

    Fields: arm_joints [right, left] tuples of state indices (proximal to distal, () for an absent arm); grippers
    [right, left] index or None; action_columns: for each state column, the raw action column that holds the same
    entity (None: the action vector is in the state's order); names: optional per-column label (docs, errors).
    """

    state_dim: int = STATE_DIM
    arm_joints: tuple[tuple[int, ...], tuple[int, ...]] | None = None
    grippers: tuple[int | None, int | None] | None = None
    action_columns: tuple[int | None, ...] | None = None
    names: tuple[str | None, ...] | None = None

    def __post_init__(self):
        if self.arm_joints is None:  # the legacy width guess: [q_L, g_L, q_R, g_R], two equal arms with grippers
            if self.grippers is not None:
                raise ValueError("StateLayout: grippers given without arm_joints")
            if self.state_dim < 4 or self.state_dim % 2:
                raise ValueError(f"state_dim must be even and >= 4 ([q_L, g_L, q_R, g_R]), got {self.state_dim}")
            j = self.state_dim // 2 - 1
            blocks = {arm: (j + 1) * STATE_ARM_ORDER.index(arm) for arm in ARMS}
            object.__setattr__(self, "arm_joints", tuple(tuple(range(blocks[a], blocks[a] + j)) for a in ARMS))
            object.__setattr__(self, "grippers", tuple(blocks[a] + j for a in ARMS))
        arm_joints = tuple(tuple(int(i) for i in js) for js in self.arm_joints)
        grippers = (
            (None, None) if self.grippers is None else tuple(None if g is None else int(g) for g in self.grippers)
        )
        if len(arm_joints) != 2 or len(grippers) != 2:
            raise ValueError(f"StateLayout: arm_joints and grippers are [right, left] pairs, got {self.arm_joints}")
        object.__setattr__(self, "arm_joints", arm_joints)
        object.__setattr__(self, "grippers", grippers)
        used = [i for js in arm_joints for i in js] + [g for g in grippers if g is not None]
        bad = [i for i in used if not 0 <= i < self.state_dim]
        if bad:
            raise ValueError(f"StateLayout: state indices {bad} outside [0, state_dim={self.state_dim})")
        dup = sorted({i for i in used if used.count(i) > 1})
        if dup:
            raise ValueError(f"StateLayout: state columns {dup} are used twice")
        if not any(arm_joints):
            raise ValueError("StateLayout: no arm has joints")
        for arm, js, g in zip(ARMS, arm_joints, grippers, strict=True):
            if not js and g is not None:
                raise ValueError(f"StateLayout: the {arm} arm has a gripper column but no joints")
        if self.action_columns is not None:
            ac = tuple(None if c is None else int(c) for c in self.action_columns)
            if len(ac) != self.state_dim:
                raise ValueError(f"StateLayout.action_columns has {len(ac)} entries, the state has {self.state_dim}")
            object.__setattr__(self, "action_columns", None if ac == tuple(range(self.state_dim)) else ac)
        if self.names is not None:
            object.__setattr__(self, "names", tuple(self.names))
            if len(self.names) != self.state_dim:
                raise ValueError(f"StateLayout.names has {len(self.names)} entries, the state has {self.state_dim}")

    @classmethod
    def builtin(cls) -> StateLayout:
        """The built-in dual 7-DoF robot: 16 dims [q_L(7), g_L, q_R(7), g_R]."""
        return cls(STATE_DIM)

    @classmethod
    def from_dims(cls, state_dim: int) -> StateLayout:
        """The legacy guess: two arms with equal DoF and one gripper each in `state_dim` dims."""
        return cls(int(state_dim))

    # ---- serialisation (norm stats and checkpoints carry the layout) -------------------------------------------
    def to_dict(self) -> dict:
        return {
            "state_dim": self.state_dim,
            "arm_joints": {a: list(js) for a, js in zip(ARMS, self.arm_joints, strict=True)},
            "grippers": dict(zip(ARMS, self.grippers, strict=True)),
            "action_columns": None if self.action_columns is None else list(self.action_columns),
            "names": None if self.names is None else list(self.names),
        }

    @classmethod
    def from_dict(cls, d: dict) -> StateLayout:
        try:
            return cls(
                int(d["state_dim"]),
                arm_joints=tuple(tuple(d["arm_joints"].get(a, ())) for a in ARMS),
                grippers=tuple(d.get("grippers", {}).get(a) for a in ARMS),
                action_columns=None if d.get("action_columns") is None else tuple(d["action_columns"]),
                names=None if d.get("names") is None else tuple(d["names"]),
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"not a stored StateLayout ({e!r}): {d!r}") from e

    # ---- queries -----------------------------------------------------------------------------------------
    @property
    def present(self) -> tuple[bool, bool]:
        """[right, left]: which arms the robot has."""
        return tuple(bool(js) for js in self.arm_joints)  # type: ignore[return-value]

    @property
    def arms(self) -> tuple[str, ...]:
        """The arms the robot has, in `ARMS` order."""
        return tuple(a for a, p in zip(ARMS, self.present, strict=True) if p)

    def has_arm(self, arm: int | str) -> bool:
        return self.present[arm_index(arm)]

    def has_gripper(self, arm: int | str) -> bool:
        return self.grippers[arm_index(arm)] is not None

    @property
    def joints_per_arm(self) -> int:
        """J of each arm; only defined when every present arm has the same DoF."""
        counts = {len(js) for js in self.arm_joints if js}
        if len(counts) != 1:
            raise ValueError(f"arms have different DoF {[len(js) for js in self.arm_joints]}: ask joint_dims(arm)")
        return counts.pop()

    def joint_slice(self, arm: int | str) -> slice:
        """Slice of one arm's joints (only for an arm whose joints are contiguous and ascending)."""
        js = self.arm_joints[arm_index(arm)]
        if not js or js != tuple(range(js[0], js[0] + len(js))):
            raise ValueError(f"the {ARMS[arm_index(arm)]} arm's joints {js} are not one contiguous slice")
        return slice(js[0], js[0] + len(js))

    def joint_dims(self, arm: int | str) -> np.ndarray:
        """Indices of one arm's joints, (J,) (empty for an absent arm)."""
        return np.asarray(self.arm_joints[arm_index(arm)], dtype=np.int64)

    def gripper_dim(self, arm: int | str) -> int:
        """Index of one arm's gripper value g in [0, 1] (1 = open)."""
        g = self.grippers[arm_index(arm)]
        if g is None:
            raise ValueError(f"the {ARMS[arm_index(arm)]} arm has no gripper in this state layout")
        return g

    @property
    def arm_joint_dims(self) -> np.ndarray:
        """Joint indices of the present arms in state-vector arm order [q_L, q_R] (grippers excluded), (sum J,)."""
        return np.concatenate([self.joint_dims(arm) for arm in STATE_ARM_ORDER]).astype(np.int64)

    @property
    def arm_channels(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """[right, left] (start, stop) of each arm's joints (contiguous layouts only; see `joint_dims`)."""
        return tuple((self.joint_slice(a).start, self.joint_slice(a).stop) for a in ARMS)  # type: ignore[return-value]

    def arm_joint_mask(self, width: int | None = None) -> np.ndarray:
        """[right, left] bool masks (2, width) of each arm's joint columns (all False for an absent arm)."""
        width = self.state_dim if width is None else width
        if width < self.state_dim:
            raise ValueError(f"mask width {width} is narrower than the state ({self.state_dim})")
        m = np.zeros((2, width), dtype=bool)
        for k, js in enumerate(self.arm_joints):
            m[k, list(js)] = True
        return m

    def delta_mask(self, width: int | None = None) -> np.ndarray:
        """Bool mask over `width` (default state_dim) dims: True on arm joints (delta-encoded), False elsewhere."""
        return self.arm_joint_mask(width).any(axis=0)

    def actions_to_state_order(self, raw: np.ndarray) -> np.ndarray:
        """A dataset's raw action rows (..., >= state_dim) in the state's column order (identity when the dataset
        orders them as its state); entries the action vector does not hold are 0."""
        raw = np.asarray(raw)
        if self.action_columns is None:
            return raw
        out = np.zeros(raw.shape[:-1] + (max(raw.shape[-1], self.state_dim),), raw.dtype)
        for i, c in enumerate(self.action_columns):
            if c is not None:
                out[..., i] = raw[..., c]
        return out

    def _check(self, x) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim < 1 or x.shape[-1] < self.state_dim:
            raise ValueError(
                f"expected a state/action vector with at least {self.state_dim} entries (this robot's state layout), "
                f"got shape {x.shape}"
            )
        return x

    def joints(self, x, arm: int | str) -> np.ndarray:
        """One arm's joints of a state / action vector, (..., J)."""
        return self._check(x)[..., self.joint_dims(arm)]

    def gripper(self, x, arm: int | str) -> np.ndarray:
        """One arm's gripper value of a state / action vector, (...)."""
        return self._check(x)[..., self.gripper_dim(arm)]

    def split(self, x) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """{arm: (joints (..., J), gripper (...) or None)} of a state / action vector, for the present arms."""
        x = self._check(x)
        return {
            arm: (x[..., self.joint_dims(arm)], x[..., self.gripper_dim(arm)] if self.has_gripper(arm) else None)
            for arm in self.arms
        }

    def join(self, arms: dict[str, tuple]) -> np.ndarray:
        """Inverse of `split`: {arm: (joints (J,), gripper)} for the present arms -> the float64 vector (state_dim,)
        (columns the layout does not use are 0)."""
        missing = [a for a in self.arms if a not in arms]
        if missing:
            need = "both arms" if len(self.arms) == 2 else "the arm"
            raise ValueError(f"StateLayout.join needs {need} {self.arms}, missing {missing}")
        out = np.zeros(self.state_dim, np.float64)
        for arm in self.arms:
            q, g = arms[arm]
            q = np.asarray(q, np.float64)
            dims = self.joint_dims(arm)
            if q.shape != (len(dims),):
                raise ValueError(f"{arm} arm: expected {len(dims)} joints, got shape {q.shape}")
            out[dims] = q
            if self.has_gripper(arm):
                out[self.gripper_dim(arm)] = float(g)
        return out
