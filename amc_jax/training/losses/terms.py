"""What the stage objectives share: masked means, cosines, the per-arm reductions, the batch's flow mask, the flow
noise and time, and the static-or-traced branch of the z_M sub-phases. The paper's loss terms are ops
(`amc_jax.ops.losses`, `amc_jax.ops.sphere`), not defined here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.conventions import LabelKind
from amc_jax.ops.flow import sample_time
from amc_jax.ops.sphere import safe_normalize
from amc_jax.training.losses.config import LossConfig
from amc_jax.typing import PRNGKey

__all__ = ["cosine_distance", "kind_row_weight", "masked_mean"]


def _branch(flag, on, off):
    """`on()` where `flag` holds, else `off()`: chosen while tracing for a Python bool, a `lax.cond` (only the taken
    branch runs) for a traced one; `off`'s results are cast to `on`'s dtypes so that both branches agree."""
    if isinstance(flag, bool):
        return on() if flag else off()
    like = jax.eval_shape(on)
    return jax.lax.cond(flag, on, lambda: jax.tree.map(lambda x, s: jnp.asarray(x, s.dtype), off(), like))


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


def _arm_channel_mask(cfg: LossConfig, dim: int) -> Float[Array, "2 A"]:
    """[right, left] 0/1 masks of each arm's joint channels in the action vector (`StateLayout`)."""
    layout = cfg.layout
    if layout.state_dim > dim:
        raise ValueError(f"loss.state_dim {layout.state_dim} exceeds the action dim {dim}")
    return jnp.asarray(layout.arm_joint_mask(dim), jnp.float32)


def _row_mean_sum_arms(per_row: Float[Array, "B 2"], valid: Bool[Array, "B 2"],
                       row_weight: Float[Array, "B 2"] | None = None) -> Float[Array, ""]:  # fmt: skip
    """sum over arms of the mean over that arm's valid rows (weighted by `row_weight` where given)."""
    v = valid.astype(jnp.float32)
    if row_weight is None:
        return jnp.sum(jnp.sum(per_row * v, axis=0) / jnp.maximum(jnp.sum(v, axis=0), 1.0))
    w = v * row_weight.astype(jnp.float32)
    den = jnp.sum(w, axis=0)
    return jnp.sum(jnp.sum(per_row * w, axis=0) / jnp.where(den > 0, den, 1.0))


def kind_row_weight(kind: Int[Array, "B 2"], cfg: LossConfig) -> Float[Array, "B 2"] | None:
    """Per-row weight of the direction terms by FK label kind: `cfg.hold_row_weight` on hold rows, 1 elsewhere;
    None at the default 1 (the unweighted mean, bit for bit)."""
    if cfg.hold_row_weight == 1.0:
        return None
    return jnp.where(kind == LabelKind.HOLD, jnp.float32(cfg.hold_row_weight), jnp.float32(1.0))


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
