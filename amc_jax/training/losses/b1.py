"""B1: the force predictor's future 120 Hz wrench increments under smooth L1."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.terms import _check_batch
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = ["b1_future_target", "b1_loss", "smooth_l1"]


def smooth_l1(x: Float[Array, "..."], beta: float = 1.0) -> Float[Array, "..."]:
    """Smooth L1: 0.5 x^2 / beta for |x| < beta, else |x| - 0.5 beta (the B1 force-increment loss)."""
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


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
