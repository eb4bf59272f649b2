"""B2: the RTC flow loss on the unexecuted suffix conditioned on z_exec, plus the force free-cone hinge."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array

from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import velocity_target
from amc_jax.ops.sphere import free_cone_hinge
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.terms import _check_batch
from amc_jax.training.losses.terms import _flow_mask
from amc_jax.training.losses.terms import _noise_and_time
from amc_jax.training.losses.terms import _row_mean_sum_arms
from amc_jax.training.losses.terms import _sq_err
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = ["b2_loss"]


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
