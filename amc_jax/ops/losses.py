"""Codebook losses of the atomic grounding stage and the counterfactual hinge.

Paper: eq. (twoway) multi-positive Two-Way loss, eq. (top2-cosine) weighted-cosine loss against a normalized FK
code mixture (used for the Top-2 targets in z_T and the Top-5 targets in z_M), eq. (counterfactual) hinge.

All losses are per sample (no reduction over the batch): the training losses decide how to average, e.g. over
labeled arms only. They compute in float32 (float64 for float64 inputs).

Axis legend: `...` leading batch axes (B, and the arm axis where present); M atoms (13); Z latent width (512).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax.ops.sphere import _compute_dtype
from amc_jax.ops.sphere import safe_normalize

__all__ = ["cf_hinge", "masked_logsumexp", "mixture_target", "two_way_loss", "weighted_cosine_loss"]

TAU = 0.10  # paper: tau_a = 0.10


def masked_logsumexp(
    x: Float[ArrayLike, "... M"], mask: Bool[ArrayLike, "... M"], axis: int = -1
) -> Float[Array, "..."]:
    """log sum_{mask} exp(x) along `axis`; -inf for an empty mask, with zero (not NaN) gradients in that case."""
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), x.shape)
    any_ = jnp.any(mask, axis=axis, keepdims=True)
    m = jnp.max(jnp.where(mask, x, -jnp.inf), axis=axis, keepdims=True)
    m = jnp.where(any_, m, 0.0)
    total = jnp.sum(jnp.where(mask, jnp.exp(jnp.where(mask, x - m, 0.0)), 0.0), axis=axis, keepdims=True)
    out = jnp.where(any_, jnp.log(jnp.where(any_, total, 1.0)) + m, -jnp.inf)
    return jnp.squeeze(out, axis=axis)


def _codebook_cosines(d, codebook):
    dt = _compute_dtype(d, codebook)
    d = safe_normalize(jnp.asarray(d, dt))
    e = safe_normalize(jnp.asarray(codebook, dt))
    if e.ndim < 2 or e.shape[-1] != d.shape[-1]:
        raise ValueError(f"codebook must be (..., M, Z) with Z = {d.shape[-1]} like d, got {e.shape}")
    return jnp.einsum("...z,...mz->...m", d, e), e, d


def two_way_loss(
    d: Float[ArrayLike, "... Z"],
    codebook: Float[ArrayLike, "*#batch M Z"],
    positive_mask: Bool[ArrayLike, "... M"],
    tau: float = TAU,
) -> Float[Array, "..."]:
    """Multi-positive Two-Way loss, eq. (twoway), per sample.

        s_k = cos(d, e_k) / tau,   L = softplus( LSE_{p in P}(-s_p) + LSE_{n in N}(s_n) ),

    with P = positive_mask (nonzero entries are positives) and N its complement; d and the atoms e_k are
    normalized first. `codebook` is (M, Z) or batched like d, e.g. per-arm (2, M, Z) against d of shape (B, 2, Z).
    The first term is a soft minimum over positives and the second a soft maximum over negatives, so several
    positives can all be close to d at once (unlike a softmax over one label, where positives compete).

    Empty sets: a sample with no positives (unlabeled) gives 0 with zero gradient; a sample whose atoms are all
    positive has LSE over an empty N = -inf and also gives 0. Neither produces NaN.
    """
    if tau <= 0:
        raise ValueError(f"temperature tau must be positive, got {tau}")
    cos, _, _ = _codebook_cosines(d, codebook)
    pos = jnp.broadcast_to(jnp.asarray(positive_mask, bool), cos.shape)
    s = cos / tau
    lse_p = masked_logsumexp(-s, pos)
    lse_n = masked_logsumexp(s, ~pos)
    valid = jnp.any(pos, axis=-1) & jnp.any(~pos, axis=-1)
    arg = jnp.where(valid, lse_p + lse_n, 0.0)
    return jnp.where(valid, jnp.logaddexp(arg, 0.0), 0.0)


def mixture_target(
    codebook: Float[ArrayLike, "*#batch M Z"], weights: Float[ArrayLike, "... M"]
) -> Float[Array, "... Z"]:
    """u_P = Norm(sum_p w_p e_p), eq. (top2-cosine), with the atoms e_p normalized first.

    Weights are expected non-negative (FK mixture weights; their scale is irrelevant). All-zero weights give u = 0.
    """
    dt = _compute_dtype(codebook, weights)
    e = safe_normalize(jnp.asarray(codebook, dt))
    w = jnp.asarray(weights, dt)
    if w.shape[-1] != e.shape[-2]:
        raise ValueError(f"weights have {w.shape[-1]} atoms but the codebook has {e.shape[-2]}")
    return safe_normalize(jnp.einsum("...m,...mz->...z", w, e))


def weighted_cosine_loss(
    d: Float[ArrayLike, "... Z"], codebook: Float[ArrayLike, "*#batch M Z"], weights: Float[ArrayLike, "... M"]
) -> Float[Array, "..."]:
    """L = 1 - d^T u_P with u_P = mixture_target(codebook, weights), eq. (top2-cosine); Top-2 and Top-5 targets.

    d is normalized first. A sample with all-zero weights (no label) gives 0 with zero gradient.
    """
    dt = _compute_dtype(d, codebook, weights)
    u = mixture_target(codebook, weights)
    d = safe_normalize(jnp.asarray(d, dt))
    has = jnp.any(jnp.asarray(weights) != 0, axis=-1)
    return jnp.where(has, 1.0 - jnp.sum(d * u, axis=-1), 0.0)


def cf_hinge(
    loss_correct: Float[ArrayLike, "..."], loss_wrong: Float[ArrayLike, "..."], margin: float = 2e-3
) -> Float[Array, "..."]:
    """Counterfactual hinge [m + l_corr - l_wrong]_+, eq. (counterfactual), m = 2e-3.

    Zero, with zero gradient to both losses, once the wrong direction's flow loss exceeds the correct one's by m.
    """
    return jnp.maximum(margin + jnp.asarray(loss_correct) - jnp.asarray(loss_wrong), 0.0)
