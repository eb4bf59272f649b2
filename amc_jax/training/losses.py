"""Per-stage training objectives of the AMC recipe (paper Sec. Method, SPEC section 3).

  z_T   eq. (zt):  L_FM^DCT + 0.10 sum_a L_2way^a (eq. twoway) + 0.10 sum_a L_Top2^a (eq. top2-cosine), images dropped
  z_M   flow loss + 0.05 cos(d_M, sg d_T) + 0.015 Top-5 weighted cosine (drop rows) + 0.005 free-cone hinge on
        angle(z_M, d_M); final continuation adds 0.10 L_cf (eq. counterfactual, `counterfactual_loss`); final
        stabilization conditions on sg(teacher) directions with predicted tangent detail
  B1    smooth L1 of the force predictor's future 120 Hz wrench increments (Sec. Force-Responsive Latent Modulation)
  B2    flow loss on the unexecuted suffix at one RTC offset per example, conditioned on z_exec (eq. force),
        + 0.005 free-cone hinge on angle(z_exec, z_M)

Baselines (`TrainConfig.route` "plain" / "forcevla"): `flow_loss`, the plain flow-matching objective of the stage
(z_T: the DCT target on `flow_mask`, vision withheld; z_M: the actions, full observation) with no latent (z = None).

Flow matching is `amc_jax.ops.flow` (SPEC section 1, openpi): t=1 noise, t=0 data, x_t = t noise + (1 - t) a
(`interpolate`), target u = noise - a (`velocity_target`), t ~ Beta(1.5, 1) * 0.999 + 0.001 (`sample_time`). The loss
terms of the paper are the ops of `amc_jax.ops.losses` and `amc_jax.ops.sphere`.

The network is reached only through `amc_jax.training.model_view.Policy`. The free-cone hinges take their cap from
the policy (`policy.theta_max` for z_M, `policy.force_theta_max` for B2): the bound the model's own spherical update
applies, set once per run in `TrainConfig.model` (there is no separate loss knob for it).

Averaging: every term is a mean over the elements (or rows) it is defined on, with an empty set contributing 0;
per-arm terms are summed over the two arms as in eq. (zt).

Axis legend: B batch, H action horizon, A action dim (32), Z latent width, M atoms (13), W 120 Hz wrench samples,
C wrench channels; the arm axis (size 2) is ordered [right, left].
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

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
from amc_jax.nn.routes import get_route
from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import sample_time
from amc_jax.ops.flow import velocity_target
from amc_jax.ops.losses import TAU
from amc_jax.ops.losses import cf_hinge
from amc_jax.ops.losses import mixture_target
from amc_jax.ops.losses import two_way_loss
from amc_jax.ops.losses import weighted_cosine_loss
from amc_jax.ops.sphere import free_cone_hinge
from amc_jax.ops.sphere import safe_normalize
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = [
    "CF_METRICS",
    "STAGES",
    "LossConfig",
    "Phase",
    "b1_future_target",
    "b1_loss",
    "b2_loss",
    "counterfactual_loss",
    "flow_loss",
    "masked_mean",
    "smooth_l1",
    "stage_loss",
    "zm_loss",
    "zt_loss",
]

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


def _branch(flag, on, off):
    """`on()` where `flag` holds, else `off()`: chosen while tracing for a Python bool, a `lax.cond` (only the taken
    branch runs) for a traced one; `off`'s results are cast to `on`'s dtypes so that both branches agree."""
    if isinstance(flag, bool):
        return on() if flag else off()
    like = jax.eval_shape(on)
    return jax.lax.cond(flag, on, lambda: jax.tree.map(lambda x, s: jnp.asarray(x, s.dtype), off(), like))


# ---------------------------------------------------------------------------------------------- loss terms


def masked_mean(x: Float[Array, "..."], mask: Float[Array, "..."]) -> Float[Array, ""]:
    """sum(mask * x) / sum(mask), and 0 when the mask is empty (no NaN, zero gradient)."""
    mask = jnp.broadcast_to(mask, x.shape).astype(jnp.float32)
    return jnp.sum(mask * x.astype(jnp.float32)) / jnp.maximum(jnp.sum(mask), 1.0)


def _cosines(d: Float[Array, "... Z"], codebook: Float[Array, "... M Z"]) -> Float[Array, "... M"]:
    d = safe_normalize(d.astype(jnp.float32))
    e = safe_normalize(codebook.astype(jnp.float32))
    return jnp.einsum("...z,...mz->...m", d, e)


def cosine_distance(a: Float[Array, "... Z"], b: Float[Array, "... Z"]) -> Float[Array, "..."]:
    """1 - cos(a, b)."""
    return 1.0 - jnp.sum(safe_normalize(a.astype(jnp.float32)) * safe_normalize(b.astype(jnp.float32)), axis=-1)


def smooth_l1(x: Float[Array, "..."], beta: float = 1.0) -> Float[Array, "..."]:
    """Smooth L1: 0.5 x^2 / beta for |x| < beta, else |x| - 0.5 beta (the B1 force-increment loss)."""
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def _arm_channel_mask(cfg: LossConfig, dim: int) -> Float[Array, "2 A"]:
    """[right, left] 0/1 masks of each arm's joint channels in the action vector (`StateLayout`)."""
    layout = cfg.layout
    if layout.state_dim > dim:
        raise ValueError(f"loss.state_dim {layout.state_dim} exceeds the action dim {dim}")
    return jnp.asarray(layout.arm_joint_mask(dim), jnp.float32)


def _row_mean_sum_arms(per_row: Float[Array, "B 2"], valid: Bool[Array, "B 2"]) -> Float[Array, ""]:
    """sum over arms of the mean over that arm's valid rows."""
    v = valid.astype(jnp.float32)
    return jnp.sum(jnp.sum(per_row * v, axis=0) / jnp.maximum(jnp.sum(v, axis=0), 1.0))


def _check_batch(batch: dict, keys: tuple[str, ...], stage: str) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"stage {stage}: the training batch lacks {missing} (has {sorted(batch)})")


def _flow_mask(batch: dict) -> Float[Array, "B H A"]:
    """The batch's flow mask, as the data pipeline wrote it (`DataConfig.flow_mask`, `mask_padded_steps`).

    Steps padded past the episode end are not removed here: the sampler integrates every step and channel of x_t,
    and one whose velocity was never trained leaves the noise path and corrupts the rest of the chunk through the
    shared input projection and attention (openpi trains all 32 dims and all H steps; issue 16).
    """
    return batch["flow_mask"].astype(jnp.float32)


def _noise_and_time(rng: PRNGKey, actions: Float[Array, "B H A"]) -> tuple[Float[Array, "B H A"], Float[Array, " B"]]:
    """Flow noise and one flow time per example (`ops.flow.sample_time`)."""
    k_noise, k_time = jax.random.split(rng)
    noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
    return noise, sample_time(k_time, actions.shape[:1])


def _sq_err(v: Float[Array, "B H A"], target: Float[Array, "B H A"]) -> Float[Array, "B H A"]:
    return jnp.square(v.astype(jnp.float32) - target)


# ---------------------------------------------------------------------------------------------- stage objectives


def zt_loss(policy: Policy, params: Params, batch: dict, rng: PRNGKey, cfg: LossConfig) -> tuple[Array, dict]:
    """z_T grounding with vision withheld, eq. (zt).

    The flow target of the labeled arm's joints is the K=3 DCT-II low-pass reconstruction (`dct_target`), which
    replaces the actions in both x_t and u on the channels of `flow_mask`; the loss is the mean squared velocity
    error over `flow_mask` (grippers, unlabeled arm and padding carry 0). The Two-Way and Top-2 terms act on rows
    with an atomic label (single / dual / hold), positives = atoms with label weight > 0.
    """
    _check_batch(batch, ("actions", "dct_target", "flow_mask", "label_kind", "label_weights"), "zt")
    actions = batch["actions"].astype(jnp.float32)
    fmask = _flow_mask(batch)
    target_actions = jnp.where(fmask > 0, batch["dct_target"].astype(jnp.float32), actions)
    noise, t = _noise_and_time(rng, actions)
    time = jnp.broadcast_to(t[:, None], actions.shape[:2])

    prefix = policy.encode(params, batch, vision=False)
    coords = policy.coordinates(params, prefix)
    z = coords.d if cfg.zt_condition == "d" else coords.z_M
    v = policy.velocity(params, prefix, interpolate(noise, target_actions, time), time, z)
    l_fm = masked_mean(_sq_err(v, velocity_target(noise, target_actions)), fmask)

    codebook = policy.codebook(params)
    weights = batch["label_weights"].astype(jnp.float32)
    valid = jnp.isin(batch["label_kind"], jnp.asarray(cfg.atomic_kinds))
    l_2way = _row_mean_sum_arms(two_way_loss(coords.d, codebook[None], weights > 0, cfg.tau), valid)
    l_top2 = _row_mean_sum_arms(weighted_cosine_loss(coords.d, codebook[None], weights), valid)
    loss = l_fm + cfg.w_two_way * l_2way + cfg.w_top2 * l_top2
    return loss, {"loss": loss, "flow_dct": l_fm, "two_way": l_2way, "top2": l_top2, "rows_atomic": jnp.sum(valid)}


def _per_arm_flow(err: Float[Array, "B H A"], fmask, arm_mask: Float[Array, "B A"]) -> Float[Array, " B"]:
    m = fmask * arm_mask[:, None, :]
    return jnp.sum(err * m, axis=(1, 2)) / jnp.maximum(jnp.sum(m, axis=(1, 2)), 1.0)


def counterfactual_loss(
    policy: Policy,
    params: Params,
    prefix,
    x_t: Float[Array, "B H A"],
    time: Float[Array, "B H"],
    target: Float[Array, "B H A"],
    err: Float[Array, "B H A"],
    fmask: Float[Array, "B H A"],
    base_d: Float[Array, "B 2 Z"],
    codebook: Float[Array, "2 M Z"],
    weights: Float[Array, "B 2 M"],
    atomic: Bool[Array, "B 2"],
    rng: PRNGKey,
    cfg: LossConfig,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """L_cf of the z_M final continuation, eq. (counterfactual), and the mean flow-loss gap (wrong - correct).

    A second velocity pass with the same prefix, x_t and time replaces one supervised arm's direction in `base_d`
    (chosen at random among the row's atomic arms) by its hardest negative atom (highest cosine to `base_d` outside
    the positives); the hinge compares that arm's flow loss under the wrong direction with `err`, its flow loss
    under the conditioning direction. Rows without an atomic arm contribute 0.
    """
    score = jnp.where(atomic, jax.random.uniform(rng, atomic.shape), -1.0)
    arm = jnp.argmax(score, axis=-1)  # (B,)
    has = jnp.any(atomic, axis=-1).astype(jnp.float32)
    arm_onehot = jax.nn.one_hot(arm, 2, dtype=jnp.float32)  # (B, 2)
    sims = _cosines(jax.lax.stop_gradient(base_d), codebook[None])  # (B, 2, M)
    sims = jnp.where(weights > 0, -jnp.inf, sims)
    neg = jnp.argmax(sims, axis=-1)  # (B, 2): hardest non-positive atom per arm
    e_neg = safe_normalize(codebook)[jnp.arange(2)[None, :], neg]  # (B, 2, Z)
    d_cf = jnp.where(arm_onehot[..., None] > 0, e_neg, base_d)
    z_cf = policy.coordinates(params, prefix, d_override=d_cf).z_M
    err_cf = _sq_err(policy.velocity(params, prefix, x_t, time, z_cf), target)
    arm_mask = arm_onehot @ _arm_channel_mask(cfg, x_t.shape[-1])  # (B, A)
    l_corr = _per_arm_flow(err, fmask, arm_mask)
    l_wrong = _per_arm_flow(err_cf, fmask, arm_mask)
    return masked_mean(cf_hinge(l_corr, l_wrong, cfg.cf_margin), has), masked_mean(l_wrong - l_corr, has)


def zm_loss(
    policy: Policy, params: Params, batch: dict, rng: PRNGKey, cfg: LossConfig, phase: Phase = Phase()
) -> tuple[Array, dict]:
    """z_M full observation (paper Sec. Full-Observation Motion Latent).

    teacher d_T = the batch's `teacher_d` (frozen z_T, atomic prompt, vision-free: `training.teacher`) or, without
    one (loss.teacher="online"), sg(vision-free direction of the training model on the row's prompt); atomic rows
    (with a valid teacher) align d_M to it,
    drop rows to their frozen Top-5 mixture u_P; the free-cone hinge bounds angle(z_M, d_M) (cap: the model's
    theta_max). With `phase.stabilize` the expert is conditioned on S(teacher, r_M) (teacher d_T on atomic rows, u_P
    on drop rows, d_M elsewhere) with the tangent detail still predicted. With `phase.counterfactual`,
    `counterfactual_loss` adds L_cf.
    """
    _check_batch(batch, ("actions", "flow_mask", "label_kind", "label_weights"), "zm")
    actions = batch["actions"].astype(jnp.float32)
    fmask = _flow_mask(batch)
    k_flow, k_arm = jax.random.split(rng)
    noise, t = _noise_and_time(k_flow, actions)
    time = jnp.broadcast_to(t[:, None], actions.shape[:2])
    x_t, target = interpolate(noise, actions, time), velocity_target(noise, actions)

    prefix = policy.encode(params, batch, vision=True)
    coords = policy.coordinates(params, prefix)
    d_m = coords.d
    codebook = jax.lax.stop_gradient(policy.codebook(params))
    weights = batch["label_weights"].astype(jnp.float32)
    kind = batch["label_kind"]
    atomic = jnp.isin(kind, jnp.asarray(cfg.atomic_kinds))
    if "teacher_d" in batch:  # the frozen z_T direction on the atomic prompt (training.teacher)
        d_t = jax.lax.stop_gradient(batch["teacher_d"].astype(d_m.dtype))
        taught = atomic & batch["teacher_valid"].astype(bool)
    else:  # loss.teacher="online": the training parameters, vision-free, on the row's own prompt
        teacher_prefix = policy.encode(params, batch, vision=False)
        d_t = jax.lax.stop_gradient(policy.coordinates(params, teacher_prefix).d)
        taught = atomic
    drop = kind == LabelKind.DROP

    l_teacher = _row_mean_sum_arms(cosine_distance(d_m, d_t), taught)
    l_top5 = _row_mean_sum_arms(weighted_cosine_loss(d_m, codebook[None], weights), drop)
    present = jnp.broadcast_to(jnp.asarray(cfg.arms_present), kind.shape)  # an absent arm has no z_M to bound
    l_cone = _row_mean_sum_arms(free_cone_hinge(coords.z_M, d_m, cfg.free_angle, policy.theta_max), present)

    def stabilized():
        u_p = jax.lax.stop_gradient(mixture_target(codebook[None], weights))
        base = jnp.where(taught[..., None], d_t, jnp.where(drop[..., None], u_p, d_m))
        return base, policy.coordinates(params, prefix, d_override=base).z_M

    base_d, z = _branch(phase.stabilize, stabilized, lambda: (d_m, coords.z_M))
    err = _sq_err(policy.velocity(params, prefix, x_t, time, z), target)
    l_flow = masked_mean(err, fmask)
    loss = l_flow + cfg.w_teacher * l_teacher + cfg.w_top5 * l_top5 + cfg.w_cone * l_cone
    metrics = {"flow": l_flow, "teacher_cos": l_teacher, "top5": l_top5, "cone": l_cone}

    if phase.counterfactual is not False:  # True, or traced: L_cf (0 where the traced flag is off)
        l_cf, gap = _branch(
            phase.counterfactual,
            lambda: counterfactual_loss(
                policy, params, prefix, x_t, time, target, err, fmask, base_d, codebook, weights, atomic, k_arm, cfg
            ),
            lambda: (jnp.zeros(()), jnp.zeros(())),
        )
        loss = loss + cfg.w_cf * l_cf
        metrics.update(cf=l_cf, cf_gap=gap)
    metrics["loss"] = loss
    return loss, metrics


def b1_future_target(
    batch: dict, cfg: LossConfig
) -> tuple[Float[Array, "B 2 W C"], Float[Array, "B 2 W"], Int[Array, "B W"]]:
    """Future 120 Hz wrench increments relative to the newest slow sample, their validity and predictor indices.

    With `wrench_future` / `future_valid` in the batch, sample j is future step j + 1 (predictor index j). Otherwise
    the post-anchor window `wrench_fast` / `fast_valid` is used: it holds the newest W samples up to frame
    anchor + rtc_offset, so its sample j is future step 4 * rtc_offset - W + j + 1 (4 samples per 30 Hz frame);
    samples at or before the anchor are invalid. Only the first `cfg.b1_channels` channels (the wrench) count.
    """
    c = cfg.b1_channels
    current = batch["wrench_slow"][:, :, -1:, :c].astype(jnp.float32)
    if "wrench_future" in batch:
        future, valid = batch["wrench_future"], batch["future_valid"]
        w = future.shape[2]
        index = jnp.broadcast_to(jnp.arange(w)[None], (future.shape[0], w))
    else:
        _check_batch(batch, ("wrench_slow", "wrench_fast", "fast_valid", "rtc_offset"), "b1")
        future, valid = batch["wrench_fast"], batch["fast_valid"]
        w = future.shape[2]
        index = SAMPLES_PER_FRAME * batch["rtc_offset"][:, None] - w + jnp.arange(w)[None]
    valid = valid.astype(jnp.float32) * (index >= 0)[:, None, :]
    return future[..., :c].astype(jnp.float32) - current, valid, index


def b1_loss(policy: Policy, params: Params, batch: dict, rng: PRNGKey, cfg: LossConfig) -> tuple[Array, dict]:
    """B1: smooth L1 between predicted and measured future wrench increments over the valid future samples.

    The predictor emits increments for future steps 1..P (paper: 200 samples); each measured sample is compared
    with the prediction of its own future step (`b1_future_target`); samples beyond P are ignored.
    """
    del rng
    target, valid, index = b1_future_target(batch, cfg)
    pred = policy.force_predict(params, batch["wrench_slow"])
    if pred.ndim != 4 or pred.shape[:2] != target.shape[:2] or pred.shape[3] != target.shape[3]:
        raise ValueError(f"force_predict returned {pred.shape}; need (B, 2, steps, {target.shape[3]})")
    steps = pred.shape[2]
    valid = valid * (index < steps)[:, None, :]
    idx = jnp.clip(index, 0, steps - 1)[:, None, :, None]  # (B, 1, W, 1)
    picked = jnp.take_along_axis(pred.astype(jnp.float32), jnp.broadcast_to(idx, target.shape), axis=2)
    loss = masked_mean(smooth_l1(picked - target, cfg.b1_beta), valid[..., None])
    return loss, {"loss": loss, "force_l1": loss, "force_valid_frac": jnp.mean(valid)}


def b2_loss(policy: Policy, params: Params, batch: dict, rng: PRNGKey, cfg: LossConfig) -> tuple[Array, dict]:
    """B2: training-time RTC flow loss at one offset per example, conditioned on z_exec = S(z_M, z_F; theta_max).

    Tokens h < rtc_offset are the executed prefix: time 0, clean actions, zero loss, update_mask False; the suffix
    carries the sampled t and is uniformly supervised on `flow_mask`. The hinge on angle(z_exec, z_M) is capped at
    the model's force bound (`policy.force_theta_max`).
    """
    _check_batch(batch, ("actions", "flow_mask", "rtc_offset", "wrench_slow", "wrench_fast", "fast_valid"), "b2")
    actions = batch["actions"].astype(jnp.float32)
    fmask = _flow_mask(batch)
    noise, t = _noise_and_time(rng, actions)
    horizon = actions.shape[1]
    suffix = jnp.arange(horizon)[None, :] >= batch["rtc_offset"][:, None]  # (B, H)
    time = jnp.where(suffix, t[:, None], 0.0)  # the executed prefix is clean data (t = 0)
    x_t, target = interpolate(noise, actions, time), velocity_target(noise, actions)

    prefix = policy.encode(params, batch, vision=True)
    z_m = policy.coordinates(params, prefix).z_M
    _, z_exec = policy.force_correct(
        params, z_m, batch["wrench_slow"], batch["wrench_fast"], batch["fast_valid"], batch["rtc_offset"]
    )
    loss_mask = fmask * suffix[..., None].astype(jnp.float32)
    l_flow = masked_mean(_sq_err(policy.velocity(params, prefix, x_t, time, z_exec, suffix), target), loss_mask)
    present = jnp.broadcast_to(jnp.asarray(cfg.arms_present), z_m.shape[:2])
    l_cone = _row_mean_sum_arms(free_cone_hinge(z_exec, z_m, cfg.free_angle, policy.force_theta_max), present)
    loss = l_flow + cfg.w_cone * l_cone
    metrics = {"flow_suffix": l_flow, "force_cone": l_cone}
    if cfg.w_b2_nf_hinge > 0:
        v_nf = policy.velocity(params, prefix, x_t, time, z_m, suffix)
        l_nf = jax.lax.stop_gradient(masked_mean(_sq_err(v_nf, target), loss_mask))
        l_h = jax.nn.relu(l_flow - l_nf + cfg.b2_nf_margin)
        loss = loss + cfg.w_b2_nf_hinge * l_h
        metrics["nf_hinge"] = l_h
    metrics["loss"] = loss
    return loss, metrics


def flow_loss(policy: Policy, params: Params, batch: dict, rng: PRNGKey, cfg: LossConfig) -> tuple[Array, dict]:
    """The baselines' plain flow-matching loss (no latent: the expert is called with z = None).

    z_T: vision withheld (the policy's `vision_free_images`), the flow target on `flow_mask` is `dct_target` (the
    plain_flow recipe keeps all H modes, so it equals the actions), as eq. (zt) without the Two-Way / Top-2 terms;
    z_M: full observation, target the actions. Mean squared velocity error over `flow_mask` (padding removed), same
    noise and time distribution as the AMC objectives.
    """
    if cfg.stage not in ("zt", "zm"):
        raise ValueError(f"flow_loss: the plain flow objective covers stages zt and zm, got {cfg.stage!r}")
    zt = cfg.stage == "zt"
    _check_batch(batch, ("actions", "flow_mask") + (("dct_target",) if zt else ()), cfg.stage)
    actions = batch["actions"].astype(jnp.float32)
    fmask = _flow_mask(batch)
    target_actions = jnp.where(fmask > 0, batch["dct_target"].astype(jnp.float32), actions) if zt else actions
    noise, t = _noise_and_time(rng, actions)
    time = jnp.broadcast_to(t[:, None], actions.shape[:2])
    prefix = policy.encode(params, batch, vision=not zt)
    v = policy.velocity(params, prefix, interpolate(noise, target_actions, time), time, None)
    loss = masked_mean(_sq_err(v, velocity_target(noise, target_actions)), fmask)
    return loss, {"loss": loss, "flow": loss}


def stage_loss(
    policy: Policy,
    params: Params,
    batch: dict,
    rng: PRNGKey,
    cfg: LossConfig,
    phase: Phase = Phase(),
    route: str = "amc",
) -> tuple[Array, dict]:
    """Dispatch to the objective of `cfg.stage` (route amc) or the plain `flow_loss` (baseline routes)."""
    r = get_route(route)  # raises for an unknown route, listing the known ones
    if not r.amc_objectives:
        route = r.name
        if not phase.is_off:
            raise ValueError(f"route {route!r} has no z_M sub-phases, got {phase}")
        return flow_loss(policy, params, batch, rng, cfg)
    if cfg.stage == "zt":
        return zt_loss(policy, params, batch, rng, cfg)
    if cfg.stage == "zm":
        return zm_loss(policy, params, batch, rng, cfg, phase)
    if cfg.stage == "b1":
        return b1_loss(policy, params, batch, rng, cfg)
    return b2_loss(policy, params, batch, rng, cfg)
