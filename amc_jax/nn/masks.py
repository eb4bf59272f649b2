"""Attention masks and positions for the prefix-LM layout of pi0.5 (big_vision `make_attn_mask` semantics).

Axis legend: B batch, S sequence (keys), T query tokens.

`ar_mask[j] = True` starts a new causal block at token j: token i may attend to token j iff
cumsum(ar)[j] <= cumsum(ar)[i] and both are valid. pi0.5 uses ar = False on the whole prefix (one
bidirectional block) and ar = [True, False, ...] on the action suffix (a second block that sees the prefix
and itself, never seen by the prefix).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Bool
from jaxtyping import Int


def make_attn_mask(input_mask: Bool[ArrayLike, "B S"], ar_mask: Bool[ArrayLike, "*B S"]) -> Bool[Array, "B S S"]:
    """(B, S_q, S_kv) boolean mask: query i attends key j iff cumsum(ar)[j] <= cumsum(ar)[i], both valid."""
    input_mask = jnp.asarray(input_mask, bool)
    ar_mask = jnp.broadcast_to(jnp.asarray(ar_mask, bool), input_mask.shape)
    cumsum = jnp.cumsum(ar_mask.astype(jnp.int32), axis=-1)
    attn = cumsum[:, None, :] <= cumsum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


def positions_from_mask(
    input_mask: Bool[ArrayLike, "B S"], offset: Int[ArrayLike, " B"] | int = 0
) -> Int[Array, "B S"]:
    """RoPE positions: cumsum(input_mask) - 1 (+ offset), so padding does not advance the position."""
    pos = jnp.cumsum(jnp.asarray(input_mask, jnp.int32), axis=-1) - 1
    if isinstance(offset, int):
        return pos + offset
    return pos + jnp.asarray(offset, jnp.int32).reshape(-1, 1)


def suffix_attn_mask(
    prefix_mask: Bool[ArrayLike, "B S"], suffix_mask: Bool[ArrayLike, "B T"], suffix_ar_mask: Bool[ArrayLike, "*B T"]
) -> Bool[Array, "B T S+T"]:
    """Mask of suffix queries over [cached prefix | suffix] keys, as in a KV-cached denoise step.

    Equal to the suffix rows of make_attn_mask over the concatenation whenever suffix_ar_mask[0] is True
    (the prefix then lies entirely in earlier blocks); the tests check this identity.
    """
    t = suffix_mask.shape[1]
    prefix_part = jnp.broadcast_to(prefix_mask[:, None, :], (prefix_mask.shape[0], t, prefix_mask.shape[1]))
    suffix_part = make_attn_mask(suffix_mask, suffix_ar_mask)
    return jnp.concatenate([prefix_part & suffix_mask[:, :, None], suffix_part], axis=-1)
