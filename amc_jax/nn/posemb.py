"""Positional encodings of the pi0.5 backbone: sincos flow-time embedding and RoPE (openpi.md section a).

Axis legend: B batch, S sequence, N heads, Hd head dim, D embedding width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Float
from jaxtyping import Real


def posemb_sincos(
    pos: Real[Array, "*b"], embedding_dim: int, min_period: float = 4e-3, max_period: float = 4.0
) -> Float[Array, "*b D"]:
    """Sine-cosine embedding of a scalar per element (the flow time t), sin half first.

    period_k = min_period * (max_period / min_period) ** (k / (D/2 - 1)), k = 0..D/2-1;
    out = [sin(2 pi pos / period), cos(2 pi pos / period)]. Computed in float32 at HIGHEST precision.
    """
    if embedding_dim % 2:
        raise ValueError(f"posemb_sincos: embedding_dim must be even, got {embedding_dim}")
    fraction = jnp.linspace(0.0, 1.0, embedding_dim // 2, dtype=jnp.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.einsum("...,k->...k", pos.astype(jnp.float32), 2 * jnp.pi / period, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def apply_rope(
    x: Float[Array, "B S N Hd"], positions: Real[Array, "B S"], max_wavelength: float = 10_000.0
) -> Float[Array, "B S N Hd"]:
    """Rotary embedding with the split-halves convention (first half paired with second half), in float32.

    For pair k: theta = pos / max_wavelength ** (2k / Hd); (x1, x2) -> (x1 cos - x2 sin, x2 cos + x1 sin).
    """
    hd = x.shape[-1]
    if hd % 2:
        raise ValueError(f"apply_rope: head dim must be even, got {hd}")
    freq_exponents = 2.0 * jnp.arange(hd // 2, dtype=jnp.float32) / hd
    timescale = max_wavelength**freq_exponents
    radians = positions[..., None].astype(jnp.float32) / timescale  # (B, S, Hd/2)
    radians = radians[..., None, :]  # broadcast over heads
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)
