"""The baselines' objective (routes without AMC objectives): plain flow matching, no latent."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import velocity_target
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.terms import _check_batch
from amc_jax.training.losses.terms import _flow_mask
from amc_jax.training.losses.terms import _noise_and_time
from amc_jax.training.losses.terms import _sq_err
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = ["flow_loss"]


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
