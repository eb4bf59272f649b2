"""z_T, eq. (zt): the DCT flow target with vision withheld, plus the Two-Way and Top-2 codebook terms."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from amc_jax.ops.flow import interpolate
from amc_jax.ops.flow import velocity_target
from amc_jax.ops.losses import two_way_loss
from amc_jax.ops.losses import weighted_cosine_loss
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.terms import _check_batch
from amc_jax.training.losses.terms import _flow_mask
from amc_jax.training.losses.terms import _noise_and_time
from amc_jax.training.losses.terms import _row_mean_sum_arms
from amc_jax.training.losses.terms import _sq_err
from amc_jax.training.losses.terms import kind_row_weight
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = ["zt_loss"]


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
    row_w = kind_row_weight(batch["label_kind"], cfg)
    l_2way = _row_mean_sum_arms(two_way_loss(coords.d, codebook[None], weights > 0, cfg.tau), valid, row_w)
    l_top2 = _row_mean_sum_arms(weighted_cosine_loss(coords.d, codebook[None], weights), valid, row_w)
    loss = l_fm + cfg.w_two_way * l_2way + cfg.w_top2 * l_top2
    return loss, {"loss": loss, "flow_dct": l_fm, "two_way": l_2way, "top2": l_top2, "rows_atomic": jnp.sum(valid)}
