"""The objectives' settings: `LossConfig` (weights and constants, `--set loss.X=`) and the z_M sub-phase `Phase`."""

from __future__ import annotations

import dataclasses
import math

from jaxtyping import Array
from jaxtyping import Bool

from amc_jax.config import Retired
from amc_jax.conventions import ATOMIC_LABEL_KINDS
from amc_jax.conventions import FREE_ANGLE_DEG
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import STAGES
from amc_jax.conventions import STATE_DIM
from amc_jax.conventions import THETA_MAX_DEG
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import LabelKind
from amc_jax.conventions import StateLayout
from amc_jax.ops.losses import TAU

__all__ = ["CF_METRICS", "TEACHERS", "LossConfig", "Phase"]

TEACHERS = ("zt", "online")  # LossConfig.teacher: where the z_M teacher d_T comes from


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights and constants; defaults are the paper's (SPEC section 3) or, where it is silent, the authors'.

    The hinges' caps are the model's bounds (`TrainConfig.model.theta_max_deg`, `...force_theta_max_deg`), read from
    the policy; the flow time distribution is `ops.flow.sample_time`'s; the arm joint channels of L_cf and which
    arms exist come from `layout`: the robot spec's columns in `arm_joints` (`amc_jax.train` fills them from the
    dataset's robot), else `StateLayout.from_dims(state_dim)`. An absent arm (single-arm robot) has no rows in any
    per-arm term: its label kind is always "none", and the free-cone hinges skip it.
    """

    stage: str = "zm"
    tau: float = TAU  # codebook temperature, eq. (twoway)
    w_two_way: float = 0.10
    w_top2: float = 0.10
    w_teacher: float = 0.05  # z_M: cosine alignment of d_M to sg(d_T) (authors' code)
    w_top5: float = 0.015  # z_M: Top-5 weighted cosine on drop rows (authors' code)
    w_cone: float = 0.005  # free-cone hinge weight (z_M visual update and B2 force update)
    free_angle_deg: float = FREE_ANGLE_DEG
    w_cf: float = 0.10  # final continuation, eq. (counterfactual)
    cf_margin: float = 2e-3
    # Label kinds that carry an atomic (strict) target: single, dual and hold (a single "hold" atom).
    atomic_kinds: tuple[int, ...] = ATOMIC_LABEL_KINDS
    # Weight of a hold row against a single / dual row in the direction terms (z_T Two-Way and Top-2, z_M teacher):
    # hold outnumbers the moving rows of task episodes (issue 27, lead 2); 1.0 is the paper's plain mean.
    hold_row_weight: float = 1.0
    # z_M teacher d_T: "zt" the frozen z_T direction on the row's atomic prompt (`training.teacher`, the batch's
    # teacher_d); "online" the training parameters' vision-free direction on the row's own prompt (the earlier
    # behaviour, kept for comparison; also the fallback when a batch carries no teacher_d)
    teacher: str = "zt"
    zt_condition: str = "d"  # z_T conditions the expert on the unit directions d_T ("d") or on S(d_T, r) ("z")
    state_dim: int = STATE_DIM  # robot state width: where each arm's joints sit in the action vector (L_cf)
    # [right, left] state columns of each arm's joints, from the robot spec (() for an absent arm); None: the width
    # guess of StateLayout(state_dim). Set by amc_jax.train only where the spec differs from that guess.
    arm_joints: tuple[tuple[int, ...], tuple[int, ...]] | None = None
    b1_beta: float = 1.0  # smooth-L1 transition point
    b1_channels: int = WRENCH_DIM  # wrench channels [fx fy fz tx ty tz] predicted by B1
    w_b2_nf_hinge: float = 0.0  # authors' B2 option: relu(l(force) - sg l(no force) + margin), weight 1 there
    b2_nf_margin: float = 1e-3

    # Fields of configs saved before: they still load (amc_jax.config.Retired), `--set` of them is an error.
    RETIRED_FIELDS = {
        "cap_angle_deg": Retired(
            "the hinge's cap is the model's bound: set model.theta_max_deg (z_M) / model.force_theta_max_deg (B2)",
            same_as=THETA_MAX_DEG,
        ),
        "arm_channels": Retired(
            "the arm joint channels come from amc_jax.conventions.StateLayout (set loss.state_dim)",
            same_as=StateLayout.builtin().arm_channels,
        ),
        "samples_per_frame": Retired(
            "120 Hz samples per 30 Hz step is amc_jax.conventions.SAMPLES_PER_FRAME", same_as=SAMPLES_PER_FRAME
        ),
        "time_beta": Retired("flow time is amc_jax.ops.flow.sample_time's Beta(1.5, 1) (SPEC section 1)", (1.5, 1.0)),
    }

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"unknown stage {self.stage!r}; expected one of {STAGES}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"loss.teacher must be one of {TEACHERS}, got {self.teacher!r}")
        if self.zt_condition not in ("d", "z"):
            raise ValueError(f"zt_condition must be 'd' or 'z', got {self.zt_condition!r}")
        if self.tau <= 0:
            raise ValueError(f"tau must be > 0, got {self.tau}")
        kinds = {int(k): k.name.lower() for k in LabelKind}
        bad = [k for k in self.atomic_kinds if not isinstance(k, int) or k not in kinds]
        if bad:  # a code no label carries would silently turn the atomic losses off
            valid = ", ".join(f"{c} {n}" for c, n in kinds.items())
            raise ValueError(f"atomic_kinds holds {bad}, not label kind codes ({valid})")
        if self.arm_joints is not None:
            object.__setattr__(self, "arm_joints", tuple(tuple(int(i) for i in js) for js in self.arm_joints))
        _ = self.layout  # validates the columns

    @property
    def free_angle(self) -> float:
        return math.radians(self.free_angle_deg)

    @property
    def layout(self) -> StateLayout:
        return StateLayout(self.state_dim, arm_joints=self.arm_joints)

    @property
    def arms_present(self) -> tuple[bool, bool]:
        """[right, left]: which arms the robot has (the absent arm's terms are masked out)."""
        return self.layout.present


@dataclasses.dataclass(frozen=True)
class Phase:
    """Sub-phase of z_M: `counterfactual` adds L_cf (final continuation); `stabilize` substitutes sg teachers.

    Each flag is a Python bool (the branch is chosen while tracing: one program per phase) or a traced bool scalar
    (`training.step` derives it from the step: one program serves every phase, the branches are `lax.cond`s, and the
    L_cf metrics are reported, as 0, before the final continuation too). Both give the same loss."""

    counterfactual: bool | Bool[Array, ""] = False
    stabilize: bool | Bool[Array, ""] = False

    @property
    def is_off(self) -> bool:
        """True when both flags are statically off (the default phase; a traced flag is never off)."""
        return all(isinstance(f, bool) and not f for f in (self.counterfactual, self.stabilize))


CF_METRICS = ("cf", "cf_gap")  # the final continuation's metrics (reported as 0 before it under a traced phase)
