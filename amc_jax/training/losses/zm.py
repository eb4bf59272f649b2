"""z_M, the full-observation motion latent: flow loss, teacher alignment, Top-5 on drop rows, the free-cone hinge,
and the final continuation's counterfactual L_cf and stabilization (`Phase`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax.conventions import LabelKind
from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import velocity_target
from amc_jax.ops.losses import cf_hinge
from amc_jax.ops.losses import mixture_target
from amc_jax.ops.losses import weighted_cosine_loss
from amc_jax.ops.sphere import free_cone_hinge
from amc_jax.ops.sphere import safe_normalize
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.config import Phase
from amc_jax.training.losses.terms import _arm_channel_mask
from amc_jax.training.losses.terms import _branch
from amc_jax.training.losses.terms import _check_batch
from amc_jax.training.losses.terms import _cosines
from amc_jax.training.losses.terms import _flow_mask
from amc_jax.training.losses.terms import _noise_and_time
from amc_jax.training.losses.terms import _row_mean_sum_arms
from amc_jax.training.losses.terms import _sq_err
from amc_jax.training.losses.terms import cosine_distance
from amc_jax.training.losses.terms import kind_row_weight
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = ["counterfactual_loss", "zm_loss"]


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
    policy: Policy,
    params: Params,
    batch: dict,
    rng: PRNGKey,
    cfg: LossConfig,
    phase: Phase = Phase(),  # noqa: B008 - frozen, so one shared default is safe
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

    l_teacher = _row_mean_sum_arms(cosine_distance(d_m, d_t), taught, kind_row_weight(kind, cfg))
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
